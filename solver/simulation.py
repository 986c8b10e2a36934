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
8. liquid.compact (removed particles, and every `reorder_interval` substeps the reorder by
   cell), coupler.ledger.

Steps 2-8 (`_device_substep`) read nothing back and allocate nothing: on CUDA they are
recorded once into one CUDA graph and replayed with one launch per substep.

The solver imports only warp and numpy.
"""

from __future__ import annotations

import contextlib

import numpy as np
import warp as wp

from .spec import SceneSpec
from .host_copies import HostStaging
from .streams import run_beside, side_stream


def _no_mark(name: str):
    return None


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
        """Replay the device part of each substep from a CUDA graph on the GPU."""
        self.graph_ok = True
        """False once graph capture failed or is unsupported (eager from then on)."""
        self._warm = False
        self._graph = None
        """CUDA graph of `_device_substep` (recorded on the second substep), or None; with the
        concurrent cloth or diffusion on CUDA, the graphs of `_record_parts`."""
        self._stage_graphs = None
        """[(stage name, graph)] of a per-stage recording (profiled runs), or None."""
        self.substep_hooks = []
        """Callables run after every substep (benchmarks: device-side statistics launches)."""
        with wp.ScopedDevice(self.device):
            self.liquid = LiquidSolver(scene, self.device)
            self.cloth = ClothSolver(scene, self.device)
            self.coupler = Coupler(scene, self.liquid, self.cloth, self.device)
        self.concurrent_cloth = bool(self.coupler.has_cloth and self.coupler.concurrent_cloth)
        """The cloth steps beside the liquid (CouplingParams.concurrent_cloth; `_concurrent_parts`)."""
        self._cloth_stream = side_stream(self.device, self.concurrent_cloth)
        """The concurrent cloth's stream on CUDA (made here, never in the step), else None."""
        from .health import HealthMonitor

        self.health = HealthMonitor(self.liquid, self.cloth, self.coupler, self.device)
        """Per-frame blow-up checks (solver/health.py); `health.limits.enabled = False` turns them off."""
        self._check_staging = HostStaging(self.device)
        """Pinned host buffers of the batched read of the frame checks (end_frame_checks)."""

    # ----------------------------------------------------------------------------------
    def prime(self):
        """Before the first frame is written: emit sources that start at t = 0, place pores."""
        with wp.ScopedDevice(self.device):
            self.liquid.update_colliders(self.time)
            self.cloth.update_control(self.time)
            self.liquid.emit_sources(self.time, 0.0)
            self.coupler.update_pore_particles()

    def substep(self):
        """Advance one fixed substep dt: control on the host (time-dependent launches), then
        the device part (`_device_substep`), replayed from one CUDA graph on the GPU."""
        dt = self.dt
        t = self.time
        prof = self.profiler
        with wp.ScopedDevice(self.device):
            self._control(t, dt)
            if prof is not None:
                prof.mark("control")
            if self._graph_path():
                self._replay_substep(dt)
            else:
                self._device_substep(dt, prof.mark if prof is not None else None)
            for hook in self.substep_hooks:
                hook()
        self.time = t + dt

    def _control(self, t: float, dt: float):
        """Step 1: animated colliders and pins at t + dt, sources due in [t, t + dt) (a few
        launches whose arguments depend on the time; no host read)."""
        self.liquid.update_colliders(t + dt)
        self.cloth.update_control(t + dt)
        self.liquid.emit_sources(t, dt)

    def _device_substep(self, dt: float, mark=None):
        """Steps 2-8 of the substep (docs/architecture.md): everything after the control.

        No host read, no allocation, the same launches every substep (the data-dependent
        loops of DFSPH and of the cloth run on the device with `wp.capture_while`), so it is
        recorded once into a CUDA graph (`_replay_substep`). `mark(name)` ends a stage (the
        profiler's timing events, or the segment boundaries of a per-stage recording)."""
        if self.concurrent_cloth:
            parts = self._concurrent_parts(dt, mark)
            if mark is None:  # the cloth beside the liquid (a profiled substep runs them in turn)
                self._run_parts(parts)
            else:
                for part in parts:
                    part()
            return
        beside = mark is None  # (a profiled substep runs the concurrent parts in turn)
        mark = mark or _no_mark
        liq = self.liquid
        with self._marks(mark):
            # (porous.concurrent_diffusion: the last substep's diffusion beside steps 2-5)
            join_diffusion = self.coupler.fork_diffusion(beside=beside)
            self.coupler.update_pore_particles()
            mark("coupling_pores")
            liq.step(dt)  # host bookkeeping of step() runs once, while recording
            self.coupler.liquid_cloth_ccd(dt)
            mark("liquid_cloth_ccd")
            join_diffusion()
            self.coupler.liquid_to_cloth_forces()
            mark("coupling_forces")
            self.cloth.step(dt)
            mark("cloth_pd_collisions")
            self.coupler.porous_step(dt)
            mark("porous")
            liq.compact()
            mark("compact")

    @contextlib.contextmanager
    def _marks(self, mark):
        """The liquid, the coupler and the cloth mark their own sub-stages with `mark` inside
        (None for `_no_mark`: an unprofiled substep, whose parts may then fork onto side streams
        where a profiled one runs them in turn, e.g. the liquid's boundary update)."""
        self.liquid.mark = self.coupler.mark = self.cloth.mark = None if mark is _no_mark else mark
        try:
            yield
        finally:
            self.liquid.mark = self.coupler.mark = self.cloth.mark = None

    def _concurrent_parts(self, dt: float, mark=None) -> tuple:
        """The device substep with the concurrent cloth (CouplingParams.concurrent_cloth), in
        four parts: (pre, cloth, liquid, post). `cloth` reads and writes nothing that `liquid`
        reads or writes, so it may run on a second stream beside it, between `pre` and `post`:

        pre:    2. pore particles from the cloth (and the cloth copied for CCD pass 1);
                6a. the liquid's forces of the *previous* substep and the liquid attached at
                the start of this one -> cloth.external_force, the added mass (A1-A2, A4);
        cloth:  6b. cloth.step (PD + collisions);
        liquid: 3-4. liquid.step; 5. CCD pass 1 against the cloth's copy (its momentum held);
        post:   pass 1's momentum to the cloth's next step; 7. porous_step (A3 first); 8. compact.

        The serial order (docs/architecture.md) instead gives the cloth the liquid's forces of
        the same substep; here they arrive one substep later (docs/wet_cloth.md)."""
        mk = mark or _no_mark
        liq, co, cl = self.liquid, self.coupler, self.cloth

        def marked(fn):
            def run():
                with self._marks(mk):
                    fn()
            return run

        def pre():
            join_diffusion = co.fork_diffusion(beside=mark is None)  # (porous.concurrent_diffusion)
            co.update_pore_particles()
            mk("coupling_pores")
            join_diffusion()
            co.liquid_to_cloth_forces()  # (liquid.pore_force: the previous substep's)
            mk("coupling_forces")

        def cloth():
            cl.step(dt)
            mk("cloth_pd_collisions")

        def liquid():
            liq.step(dt)  # host bookkeeping of step() runs once, while recording
            co.liquid_cloth_ccd(dt)
            mk("liquid_cloth_ccd")

        def post():
            co.join_concurrent_cloth()
            co.porous_step(dt)
            mk("porous")
            liq.compact()
            mk("compact")

        return tuple(marked(f) for f in (pre, cloth, liquid, post))

    def _beside_liquid_parts(self, dt: float) -> tuple:
        """The serial substep as parts for CUDA graphs, (None, side, main, post), where work
        beside the liquid step pays: the last substep's deferred diffusion and the wet weight
        it gives the cloth (porous.concurrent_diffusion, coupler._deferred_diffusion), then the
        work that reads only the cloth as it stands (coupling.overlap_cloth_prep: the wet
        bonds' search, ClothSolver.prepare_step, CCD pass 1's mesh, coupler.
        prepare_ccd_pass1, and the attachment's pore grid, coupler.prepare_attach_grid).
        `side` is replayed on a second stream beside `main` (steps 2-4: pores and the liquid
        step; with the concurrent diffusion alone also CCD pass 1), `post` (the rest: CCD pass
        1, forces, cloth, porous_step, compaction) waits for both; inside `post`, CCD pass 2's
        mesh and the porous stages' pore grid are made beside (A3)'s share and CCD pass 2
        (coupler.porous_step).
        Inside one capture a forked stream cannot stay unjoined across the liquid's
        `wp.capture_while` loops (CUDA error 904, measured on an H200 in the eighteenth
        session), so the side part is a graph of its own. The same launches as
        `_device_substep`, on the same inputs.

        With CouplingParams.side_after_lists the parts are (lists, side, solves, post): the
        pores and the liquid's grids and lists first (`liquid.step_lists`), then the side part
        beside the rest of the liquid step (`liquid.step_solves`) instead of beside all of it.
        The side part reads and writes nothing of the liquid step either way."""
        liq, co, cl = self.liquid, self.coupler, self.cloth
        diffuse = bool(co.has_cloth and co.concurrent_diffusion)
        overlap = bool(co.overlap_prep and co._prep_stream is not None)
        after_lists = bool(getattr(self.scene.coupling, "side_after_lists", False))

        def marked(fn):
            def run():
                with self._marks(_no_mark):
                    fn()
            return run

        def side():
            if diffuse:
                co._deferred_diffusion()
            if overlap:
                cl.prepare_step()
                co.prepare_ccd_pass1()
                co.prepare_attach_grid()

        def lists():
            co.update_pore_particles()
            liq.step_lists(dt)

        def solves():
            liq.step_solves(dt)  # (the host bookkeeping of step() here, once, while recording)
            if not overlap:
                co.liquid_cloth_ccd(dt)

        def main():  # (liquid.step is step_lists then step_solves)
            lists()
            solves()

        def post():
            if overlap:
                co.liquid_cloth_ccd(dt, prepared=True)
            co.liquid_to_cloth_forces(grid_ready=overlap)
            cl.step(dt, prepared=overlap)
            co.porous_step(dt, prep_beside=overlap)
            liq.compact()

        if after_lists:
            return (marked(lists), marked(side), marked(solves), marked(post))
        return (None, marked(side), marked(main), marked(post))

    def _multi_graph(self):
        """(parts, side stream) of a substep replayed as several CUDA graphs on two streams
        (the concurrent cloth; else, in the serial order, the concurrent diffusion or the
        overlapped cloth preparation), or None."""
        if self.concurrent_cloth and self._cloth_stream is not None:
            return self._concurrent_parts, self._cloth_stream
        co = self.coupler
        if co.has_cloth and co.concurrent_diffusion and co._diffusion_stream is not None:
            return self._beside_liquid_parts, co._diffusion_stream
        if co.overlap_prep and co._prep_stream is not None:
            return self._beside_liquid_parts, co._prep_stream
        return None

    def _run_parts(self, parts):
        """pre; cloth on the side stream beside liquid on the current one; join; post."""
        pre, cloth, liquid, post = parts
        pre()
        join = run_beside(self._cloth_stream, self.device, cloth)
        liquid()
        join()
        post()

    def _record_parts(self, dt: float, parts_of, side) -> list:
        """The four parts (pre, side, main, post) of `parts_of(dt)` (`_concurrent_parts`,
        `_beside_liquid_parts`) as CUDA graphs (None for a part that is None), the side part's
        recorded on the `side` stream (a stream forked inside one capture cannot hold the
        conditional nodes of the cloth or the liquid: `wp.capture_while` needs the stream that
        began the capture, and no fork may stay unjoined across one)."""
        graphs = []
        for k, part in enumerate(parts_of(dt)):
            if part is None:
                graphs.append(None)
                continue
            stream = side if k == 1 else wp.get_stream(self.device)
            with wp.ScopedStream(stream, sync_enter=False):
                with wp.ScopedCapture(device=self.device, stream=stream, force_module_load=False) as cap:
                    part()
            graphs.append(cap.graph)
        return graphs

    def _launch_parts(self, graphs, side):
        """Replay `_record_parts`: pre; the side part's graph on the `side` stream after it, the
        main part's on the current stream; the current stream waits for the side; post."""
        pre, beside, here, post = graphs
        main = wp.get_stream(self.device)
        if pre is not None:
            wp.capture_launch(pre)
        side.wait_stream(main)
        wp.capture_launch(beside, stream=side)
        wp.capture_launch(here)
        main.wait_stream(side)
        wp.capture_launch(post)

    def _graph_path(self) -> bool:
        return bool(self.use_graphs and self.device.is_cuda and self.graph_ok)

    def _replay_substep(self, dt: float):
        """`_device_substep(dt)` from CUDA graphs.

        The first call runs the substep eagerly (loads every module, builds the static
        boundary once), the second records it: one graph for the whole device substep (~200
        kernels plus the conditional nodes of the solver loops), replayed with one
        `wp.capture_launch` per substep. dt is baked in (fixed time step); the control stage
        updates the graph's inputs in place. With a profiler attached the substep is recorded
        as one graph per stage instead, replayed with a timing event after each, so per-stage
        times are those of graph replay. Drivers without conditional graph nodes (CUDA < 12.4)
        or a failed capture fall back to eager launches, once, with a warning."""
        prof = self.profiler
        if not self._warm:
            self._device_substep(dt)  # eager: loads modules, builds the static boundary
            self._warm = True
            return
        if not wp.is_conditional_graph_supported():
            import warnings

            warnings.warn("CUDA graphs: this driver has no conditional graph nodes; stepping eagerly",
                          RuntimeWarning)
            self.graph_ok = False
            self._device_substep(dt)
            return
        try:
            multi = self._multi_graph() if prof is None else None
            if multi is not None:  # (the concurrent cloth or diffusion: graphs on two streams)
                if self._graph is None:
                    self._graph = self._record_parts(dt, *multi)
                else:
                    self.liquid._after_step(dt)
                self._launch_parts(self._graph, multi[1])
            elif prof is None:
                if self._graph is None:
                    with wp.ScopedCapture(device=self.device, force_module_load=False) as cap:
                        self._device_substep(dt)
                    self._graph = cap.graph
                else:
                    self.liquid._after_step(dt)  # host bookkeeping the replay does not run
                wp.capture_launch(self._graph)
            else:
                if self._stage_graphs is None:
                    self._stage_graphs = _record_stages(self.device, lambda mark: self._device_substep(dt, mark))
                else:
                    self.liquid._after_step(dt)
                for name, g in self._stage_graphs:
                    wp.capture_launch(g)
                    prof.mark(name)
        except Exception as e:  # pragma: no cover - depends on the driver
            import warnings

            warnings.warn(f"CUDA graph capture failed ({e}); stepping eagerly", RuntimeWarning)
            self.graph_ok = False
            self._graph = self._stage_graphs = None
            self._device_substep(dt, prof.mark if prof is not None else None)  # this substep, eagerly

    def set_profiler(self, profiler):
        """Attach a StageProfiler (solver/profiler.py) to time every stage; None detaches.
        On the GPU the stages are then replayed from per-stage graphs (same work)."""
        self.profiler = profiler

    def step_frame(self):
        """One frame: `scene.substeps` substeps, then the frame's checks (`end_frame_checks`)."""
        self.advance_frame()
        self.end_frame_checks()

    def advance_frame(self):
        """The frame's substeps only (queued on the device; nothing read back); with
        porous.concurrent_diffusion, then the last substep's diffusion, so the frame's
        checks, output and state are those of the serial order."""
        for _ in range(self.scene.substeps):
            self.substep()
        self.coupler.flush_diffusion()
        self.frame_index += 1

    def end_frame_checks(self):
        """Once per frame, after `advance_frame`: the liquid's capacity and CFL checks, the
        blow-up checks (raises SimulationBlowUp, issue 8) and the mass ledger (raises on
        drift). Their kernels are queued first, then every word they read comes to the host in
        one batch (host_copies.HostStaging: one wait for the frame's substeps, where fourteen
        reads each waited before), then the checks run on the host copies in that order.
        `begin_frame_end` and `finish_frame_end` in one."""
        self.finish_frame_end(self.begin_frame_end())

    def begin_frame_end(self, state: bool = False) -> "FrameEnd":
        """The device half of `end_frame_checks`, queued behind the frame's substeps with
        nothing waited for: the check kernels, the batched copy of the words they read (and,
        with `state`, of the frame's output arrays, as `frame_state` copies them) into pinned
        buffers, a CUDA event, then the restart of the frame's speed maximum. The next frame's
        substeps may be queued before `finish_frame_end` (shot.pipelined_frames): they run on
        the GPU while the host checks this frame's copies. Call `finish_frame_end` before the
        next `begin_frame_end` (the buffers are reused)."""
        with wp.ScopedDevice(self.device):
            reads = self.liquid.frame_check_reads()
            if self.health.limits.enabled:
                self.health.launch()
                reads.update(self.health.reads())
            reads.update(self.coupler.launch_ledger())
            if state:
                for part, r in (("liquid", self.liquid.frame_state_reads()),
                                ("cloth", self.cloth.frame_state_reads()),
                                ("coupler", self.coupler.frame_state_reads())):
                    reads.update({f"state/{part}/{k}": v for k, v in r.items()})
            pending = self._check_staging.queue(reads)
            self.liquid.restart_frame_speed()
        return FrameEnd(pending, self.time, self.frame_index, state)

    def finish_frame_end(self, end: "FrameEnd"):
        """The host half of `end_frame_checks` for the frame `end` was queued at: waits for its
        copies only (not for work queued since), then the checks in `end_frame_checks`' order
        (raising as it does, naming that frame and its time). Returns the frame's output
        (`frame_state`'s dict) when it was queued with `state`, else None."""
        host = end.pending.collect()
        self.liquid.end_frame(end.time, host, restart=False)
        self.health.check(end.frame_index, host)
        led = self.coupler.check_ledger(host)
        end.ledger = led
        end.host = host
        if not end.state:
            return None
        out = {"time": np.float64(end.time), "frame_index": np.int64(end.frame_index)}

        def part(name):
            p = f"state/{name}/"
            return {k[len(p):]: v for k, v in host.items() if k.startswith(p)}

        out.update(self.liquid.frame_state_from(part("liquid")))
        out.update(self.cloth.frame_state_from(part("cloth")))
        out.update(self.coupler.frame_state_from(part("coupler"), ledger=led))
        return out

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
        self._invalidate_graphs()  # arrays may be re-bound: record the graphs again
        self.time = float(d["time"])
        self.frame_index = int(d["frame_index"])
        for prefix, part in (("liquid.", self.liquid), ("cloth.", self.cloth), ("coupler.", self.coupler)):
            part.load_state_dict({k[len(prefix):]: v for k, v in d.items() if k.startswith(prefix)})

    def _invalidate_graphs(self):
        self._graph = None
        self._stage_graphs = None
        self._warm = False

    def ledger(self) -> dict:
        """Mass ledger [kg]: injected, free, absorbed, in_flight, error (relative)."""
        return self.coupler.ledger()


def _record_stages(device, body) -> list:
    """Record `body(mark)` as one CUDA graph per stage: each `mark(name)` ends the capture of
    the stage that just ran and starts the next. Returns [(name, graph or None)]; work after
    the last mark is recorded under "<tail>" (empty when the body ends on a mark)."""
    stages = []
    wp.capture_begin(device=device, force_module_load=False)

    def mark(name):
        g = wp.capture_end(device=device)
        stages.append((name, g))
        wp.capture_begin(device=device, force_module_load=False)

    try:
        body(mark)
    finally:
        g = wp.capture_end(device=device)
    stages.append(("<tail>", g))
    return stages


class FrameEnd:
    """A frame's checks and output copies queued by `Simulation.begin_frame_end`, with the
    time [s] and frame index they belong to (the simulation may be a frame further when
    `finish_frame_end` reads them)."""

    __slots__ = ("pending", "time", "frame_index", "state", "ledger", "host")

    def __init__(self, pending, time: float, frame_index: int, state: bool):
        self.pending = pending
        self.time = float(time)
        """Simulated time at the end of the frame [s]."""
        self.frame_index = int(frame_index)
        self.state = bool(state)
        """The frame's output arrays were queued too."""
        self.ledger = None
        """The frame's mass ledger [kg] (coupler.ledger's dict), set by `finish_frame_end`."""
        self.host = None
        """The host copies the checks read (name -> numpy), set by `finish_frame_end`."""
