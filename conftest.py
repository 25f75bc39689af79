"""Test fixtures shared across the test folders (here at the root: a tests/conftest.py would put
tests/ on sys.path, where tests/ik would shadow the ik package)."""

from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

RrdRows = Callable[[Path], tuple[Counter, dict[str, tuple[int, int]]]]


@pytest.fixture
def rrd_rows() -> RrdRows:
    """Temporal rows per entity of an .rrd file and their capture-time range, as Rerun reads it."""
    import rerun as rr

    from uvta.capture.rerun_log import TIMELINE

    def read(rrd: Path) -> tuple[Counter, dict[str, tuple[int, int]]]:
        rows: Counter = Counter()
        span: dict[str, tuple[int, int]] = {}
        for chunk in rr.chunk.RrdReader(rrd).stream().to_chunks():
            if chunk.is_static or TIMELINE not in chunk.timeline_names:
                continue
            rows[chunk.entity_path] += chunk.num_rows
            t = chunk.to_record_batch().column(TIMELINE).cast("int64").to_numpy()
            lo, hi = span.get(chunk.entity_path, (t.min(), t.max()))
            span[chunk.entity_path] = (int(min(lo, t.min())), int(max(hi, t.max())))
        return rows, span

    return read


TinyPolicy = Callable[..., Path]


@pytest.fixture(scope="module")
def torch_one_thread() -> Iterator[None]:
    """The tiny model is overhead-bound: one thread is faster and steadier on a shared CPU
    (`pytestmark = pytest.mark.usefixtures("torch_one_thread")` in a module)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def train_tiny_policy() -> TinyPolicy:
    """Trains a tiny policy for three steps on one simulated MuJoCo robot demonstration and
    saves it; `(root, **RobotSimOptions fields) -> policy folder`."""

    def train(root: Path, **options: object) -> Path:
        import numpy as np
        import torch

        from uvta.sim.robot_episodes import RobotSimOptions, session_metadata, write_robot_episode
        from uvta.training.cache import EpisodeCache
        from uvta.training.checkpoint import save_checkpoint
        from uvta.training.config import load_config
        from uvta.training.dataset import UVTADataset, fit_normalizer, load_episodes
        from uvta.training.model import UVTAPolicy

        tiny = load_config("tiny")
        sim = RobotSimOptions(seed=4, duration_s=2.0, **options)  # type: ignore[arg-type]
        meta = session_metadata(sim, "liquid_transfer", "ep0", "sim", "2026-12-17T10:00:00")
        write_robot_episode(root / "archives" / "ep0.mcap", sim, meta)
        cache = EpisodeCache(root / "cache", image_size=tiny.model.image_size)
        episodes = load_episodes([root / "archives"], cache, progress=lambda _: None).episodes
        normalizer = fit_normalizer(episodes)
        data = UVTADataset(episodes, normalizer)
        torch.manual_seed(0)
        model = UVTAPolicy(tiny.model)
        opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
        g = np.random.default_rng(0)
        for _ in range(3):
            loss = model.loss(data.__getitems__(g.integers(0, len(data), 16).tolist()))["loss"]
            opt.zero_grad()
            loss.backward()
            opt.step()
        return save_checkpoint(root / "run" / "policy", tiny, normalizer, {"episodes": []},
                               model.state_dict())  # fmt: skip

    return train


@pytest.fixture
def stop_deadline() -> float:
    """Seconds a Ctrl-C may take to end a command: 2, stretched by how overloaded the machine
    is right now (a run queued behind other processes gets its CPU share only)."""
    import os

    return 2.0 * max(1.0, os.getloadavg()[0] / (os.cpu_count() or 1))
