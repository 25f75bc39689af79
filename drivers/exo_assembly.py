"""Exoskeleton sample assembly: TPDOs grouped by SYNC period, and per-node silence watch.

Pure logic, no bus: the driver feeds frames and times in, complete samples and one-line
problems come out.
"""

from __future__ import annotations

import collections
from collections.abc import Sequence

import numpy as np

from uvta.drivers.base import ExoReading, Sample, monotonic_ns
from uvta.drivers.exo_codec import (
    _MASK14,
    N_JOINTS,
    NMT_OPERATIONAL,
    NMT_STATES,
    NODES,
    SYNC_COUNTER_MAX,
    ExoCalibration,
    _joint_names,
    node_joints,
)


class _Pending:
    """One SYNC period being filled by the nodes' answers."""

    __slots__ = ("counts", "mask", "start_ns", "sync_ns")

    def __init__(self, start_ns: int, sync_ns: int | None) -> None:
        self.counts = [0] * N_JOINTS
        self.mask = 0
        self.start_ns = start_ns
        self.sync_ns = sync_ns


class Assembler:
    """Groups TPDOs by SYNC period into complete samples; counts what goes missing.

    A period ends delivered (every expected node answered) or dropped (a later period
    completed first, or `timeout_s` passed while other nodes answered on, or `stall_s` passed
    with the whole bus quiet); periods are finalized in seq order. seq is the unwrapped SYNC
    counter: counter = seq % 240 + 1.
    """

    def __init__(
        self,
        stream: str,
        nodes: Sequence[int],
        calibration: ExoCalibration,
        rate_hz: float,
        timeout_s: float,
        own_sync: bool,
        stall_s: float = 1.0,
    ) -> None:
        self._stream = stream
        self._nodes = tuple(nodes)
        self._expected = sum(1 << n for n in nodes)
        self._angles = calibration.angles
        self._period_ns = 1e9 / rate_hz
        # With every node quiet, a stalled adapter or host may still deliver the answers (the
        # whole bus late by tens of ms); a dead bus is told by the node watch meanwhile.
        self._stall_ns = round(max(timeout_s, stall_s) * 1e9)
        self._timeout_periods = max(1, round(timeout_s * rate_hz))
        self.newest_answered = -1  # newest seq any node has answered
        self._own_sync = own_sync
        self._pending: dict[int, _Pending] = {}
        self._head: int | None = None  # newest seq known
        self._head_ns = 0
        self.final: int | None = None  # every seq below this is delivered or dropped
        self._anchor: int | None = None  # adapter SYNC: the period we first heard, maybe partly
        self._node_seq = dict.fromkeys(NODES, -1)
        self.delivered = 0
        self.dropped = 0
        self.any_pdo_ns: int | None = None
        self.last_delivered_ns: int | None = None
        self.stats: collections.Counter[str] = collections.Counter()

    def on_sync(self, seq: int, sent_ns: int) -> None:
        """Our own SYNC number `seq` went out at `sent_ns`."""
        self._pending[seq] = _Pending(sent_ns, sent_ns)
        self._advance_head(seq, sent_ns)

    def on_foreign_sync(self, counter: int, now: int) -> None:
        """Another master's SYNC was seen on the bus (adapter-generated SYNC)."""
        seq = self._seq_of(counter, now)
        late = seq is None or (self.final is not None and seq < self.final)
        if not late and seq not in self._pending:
            self._pending[seq] = _Pending(now, None)
            self._advance_head(seq, now)

    def on_pdo(self, node: int, data: bytes | bytearray, now: int) -> list[Sample]:
        """Take one TPDO1 payload (8 bytes); returns the sample it completed, if any."""
        seq = self._seq_of(data[0], now)
        if seq is None:
            return []
        if self._own_sync:
            seq = self._in_node_order(node, data[0], seq)
        self.any_pdo_ns = now
        last = self._node_seq[node]
        if seq == last:
            self.stats["duplicate_pdos"] += 1
            return []
        if seq < last or seq < (self.final if self.final is not None else seq):
            self.stats["late_pdos"] += 1
            return []
        if not (self._expected >> node) & 1:
            self.stats["unexpected_node_pdos"] += 1
            return []
        self._node_seq[node] = seq
        self.newest_answered = max(self.newest_answered, seq)
        p = self._pending.get(seq)
        if p is None:  # first answer for a period whose SYNC we did not see
            p = self._pending[seq] = _Pending(now, None)
            self._advance_head(seq, now)
        v = int.from_bytes(data[1:8], "little")
        c, b = p.counts, 4 * (node - 1)
        c[b] = v & _MASK14
        c[b + 1] = (v >> 14) & _MASK14
        if node < 6:  # node 6 carries two joints; its other slots are unused
            c[b + 2] = (v >> 28) & _MASK14
            c[b + 3] = (v >> 42) & _MASK14
        p.mask |= 1 << node
        if p.mask != self._expected:
            return []
        self._drop_below(seq)
        del self._pending[seq]
        self.final = seq + 1
        self.delivered += 1
        self.last_delivered_ns = now
        counts = np.array(c, dtype=np.uint16)
        reading = ExoReading(angles=self._angles(counts), counts=counts, sync_counter=data[0])
        return [Sample(self._stream, seq, p.sync_ns, now, reading)]

    def expire(self, now: int, idle: bool = True) -> None:
        """Drop periods that can no longer complete.

        A period is given up once the nodes that do answer have moved `timeout_s` worth of
        periods past it. Only when nothing is waiting to be read (`idle`) does the wall clock
        count too, after `stall_s`: a reader that was starved must not drop answers still in
        its buffer, nor an adapter that stalled answers it has yet to pass on.
        """
        while self._pending:
            seq = min(self._pending)
            behind = self.newest_answered - seq > self._timeout_periods
            stale = idle and now - self._pending[seq].start_ns > self._stall_ns
            if not (behind or stale):
                return
            self._drop_below(seq + 1)

    def _advance_head(self, seq: int, t_ns: int) -> None:
        if self.final is None:
            self.final = seq
        if self._head is None or seq > self._head:
            self._head, self._head_ns = seq, t_ns

    def _seq_of(self, counter: int, now: int) -> int | None:
        """The unwrapped seq of a SYNC counter seen at `now` (None for an invalid counter)."""
        if not 1 <= counter <= SYNC_COUNTER_MAX:
            self.stats["bad_counters"] += 1
            return None
        idx = counter - 1
        head = self._head
        if head is None:
            if self._own_sync:  # before our first SYNC: an answer to someone else's
                self.stats["stray_pdos"] += 1
                return None
            self._anchor = idx
            return idx
        if self._own_sync:  # the most recent SYNC we sent with this counter
            return head - (head - idx) % SYNC_COUNTER_MAX
        # Adapter SYNC: the candidate nearest to how many periods have passed since the head.
        step = (idx - head) % SYNC_COUNTER_MAX
        expected = (now - self._head_ns) / self._period_ns
        k = max(-1, round((expected - step) / SYNC_COUNTER_MAX))
        return head + step + SYNC_COUNTER_MAX * k

    def _in_node_order(self, node: int, counter: int, latest: int) -> int:
        """The period a node's answer with this counter belongs to (our own SYNC).

        `latest` is the newest SYNC sent with the counter, which is wrong by 240 periods once
        the reader has fallen that far behind the SYNC thread. A node answers its periods in
        order, so the answer belongs to the first period that carries this counter after both
        the node's previous answer and the periods already finalized (a node silent for a
        while answers a period that is still open).
        """
        lo = max(self._node_seq.get(node, -1) + 1, self.final if self.final is not None else 0)
        first = lo + (counter - 1 - lo) % SYNC_COUNTER_MAX
        return first if first <= latest else latest

    def _drop_below(self, seq: int) -> None:
        """Finalize every period before `seq` as dropped, noting which nodes were missing."""
        if self.final is None or seq <= self.final:
            return
        lost = empty = seq - self.final
        for s in sorted(k for k in self._pending if k < seq):
            missing = self._expected & ~self._pending.pop(s).mask
            if s == self._anchor:  # joined mid-period: its earlier answers were never ours
                self.stats["partial_first_period"] += 1
                lost -= 1
                missing = 0
            for n in self._nodes:
                if (missing >> n) & 1:
                    self.stats[f"node{n}_missed"] += 1
            empty -= 1
        if empty:  # periods no node answered at all
            self.stats["unanswered_syncs"] += empty
            for n in self._nodes:
                self.stats[f"node{n}_missed"] += empty
        self.dropped += lost
        self.final = seq


class NodeWatch:
    """Per-node PDO and heartbeat ages: the silent nodes in one line, other states one each."""

    def __init__(
        self,
        nodes: Sequence[int],
        pdo_timeout_s: float,
        hb_timeout_s: float | None,
        own_sync: bool,
    ) -> None:
        self._nodes = tuple(nodes)
        self._pdo_timeout = round(pdo_timeout_s * 1e9)
        self._hb_timeout = None if hb_timeout_s is None else round(hb_timeout_s * 1e9)
        names = _joint_names()
        self._who = {
            n: f"node {n} ({names[node_joints(n)[0]]}..{names[node_joints(n)[-1]]})" for n in NODES
        }
        self._own_sync = own_sync
        self._start = monotonic_ns()
        self._pdo = dict.fromkeys(NODES, self._start)
        self._hb = dict.fromkeys(NODES, self._start)
        self._nmt: dict[int, int] = {}
        self.silent: list[int] = []

    def pdo(self, node: int, now: int) -> None:
        """Node `node` sent a TPDO at `now`."""
        self._pdo[node] = now

    def heartbeat(self, node: int, state: int, now: int) -> None:
        """Node `node` sent a heartbeat with NMT `state` at `now`."""
        self._hb[node] = now
        self._nmt[node] = state

    def problems(self, now: int, any_pdo_ns: int | None) -> list[str]:
        """One line per node that is silent or not operational; updates `silent`."""
        out, silent = [], []
        quiet: list[tuple[int, int, bool]] = []  # (PDO age, heartbeat age, heartbeat late)
        for n in self._nodes:
            pdo_age, hb_age = now - self._pdo[n], now - self._hb[n]
            if self._own_sync:
                pdo_silent = pdo_age > self._pdo_timeout
            else:  # no SYNC of ours to expect answers to: compare with the other nodes
                pdo_silent = (any_pdo_ns or 0) - self._pdo[n] > self._pdo_timeout
            hb_silent = self._hb_timeout is not None and hb_age > self._hb_timeout
            who = self._who[n]
            if pdo_silent or hb_silent:
                silent.append(n)
                quiet.append((pdo_age, hb_age, hb_silent))
            elif self._nmt.get(n, NMT_OPERATIONAL) != NMT_OPERATIONAL:
                state = NMT_STATES.get(self._nmt[n], f"0x{self._nmt[n]:02x}")
                out.append(f"{who} reports NMT state {state}")
        if silent:  # said once, naming the nodes
            out.insert(0, self._silence(silent, quiet))
        bus_quiet = now - (any_pdo_ns or self._start)
        if not self._own_sync and bus_quiet > self._pdo_timeout:
            out.insert(
                0,
                f"no PDO from any node for {bus_quiet / 1e9:.2f} s (is the adapter sending SYNC?)",
            )
        self.silent = silent
        return out

    def _silence(self, nodes: list[int], quiet: list[tuple[int, int, bool]]) -> str:
        """One line for all silent nodes: which, how long without a PDO, and heartbeats."""
        if len(nodes) == 1:
            who = self._who[nodes[0]]
        else:
            who = "nodes " + ", ".join(str(n) for n in nodes)
        pdo = max(q[0] for q in quiet) / 1e9
        heard = [n for n in nodes if n in self._nmt]
        if not heard:
            hb = "no heartbeat yet"
        elif any(q[2] for q in quiet):
            hb = f"no heartbeat for {max(q[1] for q in quiet) / 1e9:.1f} s"
        else:
            hb = f"last heartbeat {max(q[1] for q in quiet) / 1e9:.1f} s ago"
        return f"{who} silent: no PDO for {pdo:.2f} s, {hb}"


_ERROR_CLASSES = (
    (0x001, "TX timeout"), (0x002, "lost arbitration"), (0x004, "controller problem"),
    (0x008, "protocol violation"), (0x010, "transceiver problem"), (0x020, "no ACK"),
    (0x040, "bus-off"), (0x080, "bus error"), (0x100, "controller restarted"),
)  # fmt: skip


def bus_error_name(error_class: int) -> str:
    """Names of the error classes set in an error frame's id (SocketCAN's CAN_ERR_* bits)."""
    names = [name for bit, name in _ERROR_CLASSES if error_class & bit]
    return ", ".join(names) or "error frame"
