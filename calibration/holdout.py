"""Cross-validated reprojection error: does the calibration predict views it has not seen?

k-fold by view: view i is held out in fold i mod k. Each fold fits the intrinsics to the
other views (plain least squares from the full solution), then fits only the pose of each
held-out view with those intrinsics fixed and measures its corners. The figure is the rms
over every corner, each predicted by the fold that did not see its view. A fit rms well
below this says the lens model is fitting the noise of these particular views.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uvta.calibration import bundle


@dataclass
class HeldOut:
    """Held-out error of a k-fold split by view."""

    folds: int
    rms_px: float  # over all held-out corners
    per_fold_px: list[float]

    def to_dict(self) -> dict[str, object]:
        """Plain dict for JSON."""
        return {
            "folds": self.folds,
            "split": "view i held out in fold i mod folds",
            "rms_px": round(self.rms_px, 4),
            "per_fold_px": [round(x, 4) for x in self.per_fold_px],
        }


def fold_of(n_views: int, folds: int) -> np.ndarray:
    """The fold of each view: i mod folds."""
    return np.arange(n_views) % folds


def held_out_error(
    object_points: list[np.ndarray],
    image_points: list[np.ndarray],
    full: bundle.State,
    folds: int = 4,
    min_train_views: int = 4,
) -> HeldOut | None:
    """k-fold held-out rms from the full solution `full` (None when too few views)."""
    keep = [i for i, p in enumerate(image_points) if len(p) >= 4]  # a pose needs 4 points
    object_points = [object_points[i] for i in keep]
    image_points = [image_points[i] for i in keep]
    full = bundle.State(full.intr, full.R[keep], full.t[keep])
    n = len(object_points)
    if folds < 2 or n - int(np.ceil(n / folds)) < min_train_views:
        return None
    which = fold_of(n, folds)
    sq_sum, count, per_fold = 0.0, 0, []
    for f in range(folds):
        train = np.flatnonzero(which != f)
        test = np.flatnonzero(which == f)
        b = bundle.Bundle.of([object_points[i] for i in train], [image_points[i] for i in train])
        st, _ = bundle.solve(b, bundle.State(full.intr, full.R[train], full.t[train]))
        # the held-out views' poses alone, with the fold's intrinsics fixed (the full
        # solution's poses only start the solve: its minimum does not depend on them)
        bt = bundle.Bundle.of([object_points[i] for i in test], [image_points[i] for i in test])
        pose, _ = bundle.solve(bt, bundle.State(st.intr, full.R[test], full.t[test]), None, True)
        fold_sq = float(np.sum(bundle.residuals(bt, pose) ** 2))
        per_fold.append(float(np.sqrt(fold_sq / len(bt.view))))
        sq_sum += fold_sq
        count += len(bt.view)
    return HeldOut(folds, float(np.sqrt(sq_sum / max(count, 1))), per_fold)
