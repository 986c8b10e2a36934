"""The whole wet-cloth simulation: liquid (DFSPH), cloth (projective dynamics) and the coupler.

One substep, in the order of docs/architecture.md:

1. control: animated colliders and pins for time t; sources append particles into free capacity.
2. coupler.update_pore_particles: pore particles follow the cloth nodes (barycentric weights).
3-4. liquid.step: neighbour search (liquid + collider boundary + pore particles), DFSPH
     divergence-free solve, non-pressure forces, constant-density solve, advection. Reaction
     forces on pore particles are accumulated in liquid.pore_force.
5. coupler.liquid_cloth_ccd: swept particle segments vs moving cloth triangles (no tunnelling).
6. coupler.liquid_to_cloth_forces (pore forces -> nodes by w), cloth.step (PD + collisions).
7. coupler.porous_step: seed eqs 1-9 (saturation, pore flow, absorption, emission, diffusion).
8. liquid.compact (removed particles), coupler.ledger.

The solver imports only warp and numpy.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from .spec import SceneSpec


class Simulation:
    """Static model + per-step state of one shot, on one Warp device."""

    def __init__(self, scene: SceneSpec, device: str | None = None):
        from .liquid import LiquidSolver
        from .cloth.solver import ClothSolver
        from .coupling.coupler import Coupler

        self.scene = scene
        self.device = wp.get_device(device)
        self.dt = scene.frame_dt / scene.substeps
        """Fixed substep [s]."""
        self.time = 0.0
        """Simulated time [s] (float64 on the host)."""
        self.frame_index = 0
        """Frames completed since the start of the shot [count]."""
        self.profiler = None
        """Optional StageProfiler (benchmarks only)."""
        self.use_graphs = True
        """Replay capturable stages (the cloth substep) from CUDA graphs on the GPU."""
        self.cloth_graph_ok = True
        self._cloth_graph = None
        self.liquid_graph_ok = True
        self._liquid_graph = None
        with wp.ScopedDevice(self.device):
            self.liquid = LiquidSolver(scene, self.device)
            self.cloth = ClothSolver(scene, self.device)
            self.coupler = Coupler(scene, self.liquid, self.cloth, self.device)
        from .health import HealthMonitor

        self.health = HealthMonitor(self.liquid, self.cloth, self.coupler, self.device)
        """Per-frame blow-up checks (solver/health.py); `health.limits.enabled = False` turns them off."""

    # ----------------------------------------------------------------------------------
    def prime(self):
        """Before the first frame is written: emit sources that start at t = 0, place pores."""
        with wp.ScopedDevice(self.device):
            self.liquid.update_colliders(self.time)
            self.cloth.update_control(self.time)
            self.liquid.emit_sources(self.time, 0.0)
            self.coupler.update_pore_particles()

    def substep(self):
        dt = self.dt
        t = self.time
        prof = self.profiler
        mark = prof.mark if prof is not None else (lambda name: None)
        with wp.ScopedDevice(self.device):
            self.liquid.update_colliders(t + dt)
            self.cloth.update_control(t + dt)
            self.liquid.emit_sources(t, dt)
            mark("control")
            self.coupler.update_pore_particles()
            mark("coupling_pores")
            self._liquid_step(dt)  # marks its own stages when profiled (eager then)
            self.coupler.liquid_cloth_ccd(dt)
            mark("liquid_cloth_ccd")
            self.coupler.liquid_to_cloth_forces()
            mark("coupling_forces")
            self._cloth_step(dt)
            mark("cloth_pd_collisions")
            self.coupler.porous_step(dt)
            mark("porous")
            self.liquid.compact()
            mark("compact")
        self.time = t + dt

    def _cloth_step(self, dt: float):
        """cloth.step(dt), replayed from a CUDA graph on the GPU.

        The cloth substep has no host round trip (solver/cloth, tests/test_cloth_nosync.py), so
        on CUDA it is recorded once (after one eager step that loads its kernels) and replayed
        with wp.capture_launch: ~90-150 launches become one graph launch. dt is baked into the
        graph (fixed time step); the inputs (external forces, node liquid mass, pin targets,
        collider meshes) are updated in place by the other stages. Any capture failure (e.g. a
        driver without conditional graph nodes) falls back to eager stepping, once, with a
        warning.
        """
        if not (self.use_graphs and self.device.is_cuda and self.cloth_graph_ok):
            self.cloth.step(dt)
            return
        if self._cloth_graph is None:
            self.cloth.step(dt)  # eager: loads modules, the graph then replays the same work
            try:
                with wp.ScopedCapture(device=self.device, force_module_load=False) as cap:
                    self.cloth.step(dt)
                self._cloth_graph = cap.graph
            except Exception as e:  # pragma: no cover - depends on the driver
                import warnings

                warnings.warn(f"cloth: CUDA graph capture failed ({e}); stepping eagerly", RuntimeWarning)
                self.cloth_graph_ok = False
            return
        wp.capture_launch(self._cloth_graph)

    def _liquid_step(self, dt: float):
        """liquid.step(dt), replayed from a CUDA graph on the GPU.

        The liquid step has no host round trip (solver/liquid.py, tests/test_sph_nosync.py):
        both DFSPH loops are `wp.capture_while` conditional nodes, so on CUDA (drivers with
        conditional graph nodes, CUDA 12.4+) it is recorded once, after one eager step that
        loads its kernels and clears the boundary's first build, and replayed with one graph
        launch (~30 launches + 3 per solver iteration, and the host reads of the eager
        loops, become one). `emit_sources` stays outside (host-scheduled), as do
        `update_colliders` and `compact`. dt is baked in. Eager instead: `use_graphs` off, the
        CPU, no conditional nodes (a graph would unroll every solve to its iteration cap),
        a profiler attached (per-stage timing marks), or a failed capture (once, with a
        warning)."""
        liq = self.liquid
        if not (self.use_graphs and self.device.is_cuda and self.liquid_graph_ok and self.profiler is None):
            liq.step(dt)
            return
        if self._liquid_graph is None:
            liq.step(dt)  # eager: loads modules, builds the static boundary once
            if not wp.is_conditional_graph_supported():
                self.liquid_graph_ok = False
                return
            try:
                self._liquid_graph = liq.capture_step(dt)
            except Exception as e:  # pragma: no cover - depends on the driver
                import warnings

                warnings.warn(f"liquid: CUDA graph capture failed ({e}); stepping eagerly", RuntimeWarning)
                self.liquid_graph_ok = False
            return
        liq.replay_step(self._liquid_graph, dt)

    def set_profiler(self, profiler):
        """Attach a StageProfiler (solver/profiler.py) to time every stage; None detaches."""
        self.profiler = profiler
        self.liquid.profiler = profiler

    def step_frame(self):
        for _ in range(self.scene.substeps):
            self.substep()
        self.frame_index += 1
        with wp.ScopedDevice(self.device):
            self.liquid.end_frame()  # the CFL check, once per frame (one small host read)
            self.health.check(self.frame_index)  # raises SimulationBlowUp (issue 8)
        self.coupler.check_ledger()

    # ----------------------------------------------------------------------------------
    def frame_state(self) -> dict:
        """Host copy of what a frame writes: liquid particles, cloth nodes, colliders, ledger."""
        out = {"time": np.float64(self.time), "frame_index": np.int64(self.frame_index)}
        out.update(self.liquid.frame_state())
        out.update(self.cloth.frame_state())
        out.update(self.coupler.frame_state())
        return out

    def state_dict(self) -> dict:
        """Everything needed for an identical continuation (checkpoints)."""
        out = {"time": np.float64(self.time), "frame_index": np.int64(self.frame_index)}
        for prefix, part in (("liquid.", self.liquid), ("cloth.", self.cloth), ("coupler.", self.coupler)):
            for k, v in part.state_dict().items():
                out[prefix + k] = v
        return out

    def load_state_dict(self, d: dict):
        self._cloth_graph = None  # arrays may be re-bound: record the graph again
        self._liquid_graph = None
        self.time = float(d["time"])
        self.frame_index = int(d["frame_index"])
        for prefix, part in (("liquid.", self.liquid), ("cloth.", self.cloth), ("coupler.", self.coupler)):
            part.load_state_dict({k[len(prefix):]: v for k, v in d.items() if k.startswith(prefix)})

    def ledger(self) -> dict:
        """Mass ledger [kg]: injected, free, absorbed, in_flight, error (relative)."""
        return self.coupler.ledger()
