"""CUDA graphs of the policy tick, for a graph-capable backend (MuJoCo Warp on CUDA).

The first tick runs eagerly and loads every kernel; the second captures. ``"whole"`` captures the tick
(``decimation`` filtered control + physics steps) into one torch graph, the backend's launches joining
the capture (:meth:`~sidiff.sim.backend.PhysicsBackend.joined_capture`); ``"split"`` replays, per 1 ms
step, a torch graph of filter + blow-up handling + controller, the backend's own graph of its physics
(:meth:`~sidiff.sim.backend.PhysicsBackend.capture_physics`) and a torch graph of the sensing; ``"auto"``
tries them in that order and falls back to eager stepping with a warning; ``"off"`` never captures. Every
buffer the graph touches is updated in place, so reading state between ticks is always current.
"""

from __future__ import annotations

import os
import traceback
import warnings
from collections.abc import Callable
from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:  # pragma: no cover
    from sidiff.sim.core import PegInHoleSim, Signals

__all__ = ["TickGraphs"]


class TickGraphs:
    """Replays of one sim's policy tick, one per decimation. ``mode``: one of ``GRAPH_MODES``."""

    def __init__(self, sim: PegInHoleSim, mode: str) -> None:
        self.sim = sim
        self.mode = mode
        self.used = "off"
        n = sim.num_envs
        #: the tick's F_ff, read by the graphs (and by a fused step)
        self.f_hold = torch.zeros(n, 6, dtype=sim.dtype, device=sim.device)
        self._ticks: dict[int, Callable[[], None] | None] = {}  # decimation -> replay (None: eager)
        self._warm = False
        self._refs: list[tuple] = []  # graphs, streams and their static tensors, kept alive

    def tick(self, f_ff: torch.Tensor, steps: int) -> Signals:
        """One tick of ``steps`` steps holding a validated ``f_ff``: eager, or a replay."""
        sim = self.sim
        if self.mode == "off":
            return sim.eager_tick(f_ff, steps)
        if steps not in self._ticks:
            if not self._warm:
                self._warm = True
                return sim.eager_tick(f_ff, steps)
            self._ticks[steps] = self._capture(steps)
        replay = self._ticks[steps]
        if replay is None:
            return sim.eager_tick(f_ff, steps)
        self.f_hold.copy_(f_ff)
        replay()
        return sim.signals

    def _capture(self, steps: int) -> Callable[[], None] | None:
        modes = ("whole", "split") if self.mode == "auto" else (self.mode,)
        errors = []
        for mode in modes:
            try:
                replay = self._capture_whole(steps) if mode == "whole" else self._capture_split(steps)
                self.used = mode
                return replay
            except Exception as exc:  # noqa: BLE001 - reported below, the sim falls back to eager steps
                if os.environ.get("SIDIFF_DEBUG_GRAPH"):
                    traceback.print_exc()
                errors.append(f"{mode}: {type(exc).__name__}: {exc}")
                torch.cuda.synchronize(self.sim.device)
        self.used = "off"
        warnings.warn("CUDA-graph capture failed, stepping eagerly (" + "; ".join(errors) + ")", stacklevel=4)
        return None

    def _stream(self) -> torch.cuda.Stream:
        """A side stream for capturing, ordered after the current one."""
        stream = torch.cuda.Stream(self.sim.device)
        stream.wait_stream(torch.cuda.current_stream(self.sim.device))
        return stream

    def _capture_whole(self, steps: int) -> Callable[[], None]:
        sim = self.sim
        stream = self._stream()
        graph = torch.cuda.CUDAGraph()
        capture = torch.cuda.graph(graph, stream=stream, capture_error_mode="thread_local")
        with sim.backend.joined_capture(stream, capture):
            sim.eager_tick(self.f_hold, steps)
        torch.cuda.current_stream(sim.device).wait_stream(stream)
        self._refs.append((graph, stream))
        return graph.replay

    def _capture_split(self, steps: int) -> Callable[[], None]:
        sim = self.sim
        stream = self._stream()
        pre, post = torch.cuda.CUDAGraph(), torch.cuda.CUDAGraph()
        fused = sim.fused
        if fused is not None:  # the fused step's two kernels, launched on the capturing stream
            with sim.backend.stream_scope(stream), torch.cuda.graph(pre, stream=stream,
                                                                   capture_error_mode="thread_local"):
                fused.pre()
            physics = sim.backend.capture_physics(stream)
            with sim.backend.stream_scope(stream), torch.cuda.graph(post, stream=stream,
                                                                   capture_error_mode="thread_local"):
                fused.post()
            self._refs.append((pre, post, stream))
        else:
            with torch.cuda.graph(pre, stream=stream, capture_error_mode="thread_local"):
                u = sim.filter(self.f_hold)
                sim.begin_step()
                ctl = sim.control(u)
            physics = sim.backend.capture_physics(stream)
            with torch.cuda.graph(post, stream=stream, capture_error_mode="thread_local"):
                sim.backend.sense()
                sim.finish_step(u, *ctl)
                sim.f_ext_mean += sim.signals.f_ext
            self._refs.append((pre, post, stream, u, ctl))
        torch.cuda.current_stream(sim.device).wait_stream(stream)

        def replay() -> None:
            sim.f_ext_mean.zero_()
            for _ in range(steps):
                pre.replay()
                physics()
                post.replay()
            sim.f_ext_mean /= steps

        return replay
