"""New vehicles entering at the source lanes from the inflow pool."""

from __future__ import annotations

import numpy as np

from apekit.data.synthetic.traffic.fleet import Fleet, Inflow
from apekit.data.synthetic.traffic.lanes import LaneTables, choose
from apekit.data.synthetic.traffic.leaders import Leaders

_BIG = 1e9


def enter(t_next: float, lt: LaneTables, f: Fleet, ld: Leaders, inflow: Inflow,
          rng: np.random.Generator) -> None:
    """Let in, at time ``t_next``, the pool vehicles that are due where there is room behind the
    last vehicle in, at a speed that lets them follow it; draw each source's next arrival."""
    src = inflow.src
    on_src = (f.active & lt.is_source[f.lane]).nonzero()[0]
    rear = np.full(lt.L + 1, np.inf)
    np.minimum.at(rear, f.lane[on_src], f.s[on_src] - f.half[on_src])
    room_in = rear[src]
    due = ((t_next >= inflow.next_spawn) & (room_in >= inflow.room)).nonzero()[0]
    due = due[: f.n - inflow.next_row]
    if not due.size:
        return
    new = inflow.next_row + np.arange(due.size)
    inflow.next_row += due.size
    sl = src[due]
    f.lane[new] = sl
    f.s[new] = f.half[new] + 0.1
    v_first = f.v[ld.first_on[sl]]
    free_gap = np.maximum(room_in[due] - f.length[new] - 0.1 - f.s0[new], 0.0)
    f.v[new] = np.minimum(np.minimum(f.v0[new], lt.v_curve[sl]),
                          np.minimum(np.sqrt(np.minimum(v_first, _BIG) ** 2
                                             + 2.0 * f.b_c[new] * free_gap),
                                     free_gap / f.T_h[new]))
    f.active[new] = True
    f.nxt[new] = choose(lt, sl, rng.random(due.size))
    f.nxt2[new] = choose(lt, f.nxt[new], rng.random(due.size))
    inflow.next_spawn[due] = np.maximum(inflow.next_spawn[due], t_next - 1.0) + 1.0 + (
        rng.exponential(1.0, due.size) * np.maximum(inflow.headway[due] - 1.0, 0.1))
