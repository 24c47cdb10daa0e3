"""One small owner of the MuJoCo Warp model, data, captured graphs and torch views.

``WarpSim`` holds nothing but simulation state: tasks (locomotion, loco-manipulation) read and
write the torch views it exposes (``qpos``, ``qvel``, ``ctrl``, ...) and call :meth:`step`,
:meth:`reset` and :meth:`randomize`. On CUDA the ``decimation`` physics substeps are captured once
as a CUDA graph and every call is ordered on torch's current stream, so torch code before and
after a step needs no synchronisation. The same code runs on Warp's CPU device for tests.
"""

from __future__ import annotations

import contextlib
import os
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import mujoco
import torch
import warp as wp

import mujoco_warp as mjw

from ..warp_launch import warp_stream as _warp_stream
from ..warp_launch import wp_device as _wp_device

# MuJoCo Warp's overflow flags that mean a step ran without some of its contacts or constraint
# rows: its physics is not MuJoCo's. The solver's iteration limits are left out (the menagerie's
# settings run one iteration by design).
LOST_ROWS = int(mjw.OverflowType.NEFC | mjw.OverflowType.BROADPHASE | mjw.OverflowType.NARROWPHASE)

# Model fields that domain randomisation writes per world (leading dimension nworld).
BATCHED_FIELDS = ("geom_friction", "geom_solref", "body_mass", "body_ipos")


@dataclass
class SimConfig:
    # the ranges of its numbers, checked by siglona.config.from_dict with the key's full path
    RANGES = {"nworld": ">= 1", "decimation": ">= 1", "nconmax": ">= 1", "njmax": ">= 1", "max_qvel": "> 0"}

    nworld: int = 4096
    device: str = "cuda"
    decimation: int = 4
    nconmax: int = 16
    njmax: int = 96
    graph: bool = True
    # Threads that compile the physics kernels in parallel before the first step (0: serial, as
    # Warp does by default). Compilation dominates start-up on CUDA (minutes, serially); on the
    # CPU device Warp's compiles do not overlap, so -1 means one per core (at most 16) on CUDA
    # and serial on CPU.
    compile_workers: int = -1
    # |qvel| above this (or a non-finite state) marks a world as diverged.
    max_qvel: float = 1.0e3

    def __post_init__(self):
        if int(self.compile_workers) < -1:
            raise ValueError(f"sim.compile_workers must be >= -1, got {self.compile_workers}")
        for name in ("nworld", "decimation", "nconmax", "njmax"):
            if int(getattr(self, name)) <= 0:
                raise ValueError(f"sim.{name} must be a positive integer, got {getattr(self, name)}")


_SPARE_SLOTS = 4096  # where contact_table's unused contact slots write, spread out


def contact_table(geom: torch.Tensor, world: torch.Tensor, dist: torch.Tensor, nacon: torch.Tensor,
                  nworld: int, ngeom: int) -> torch.Tensor:
    """Which geoms of which world touch something: bool [nworld, ngeom] from MuJoCo Warp's contact
    arrays of the whole batch (``geom`` [n, 2], ``world`` [n], ``dist`` [n]; the first ``nacon``
    slots hold contacts). A contact counts when its slot is used and ``dist < 1e-3`` (the margin
    included). Sync-free: ``nacon`` stays a device scalar. The flags are plain stores of True, and
    the slots that do not count store into spare entries past the table, spread over them: adding
    every slot into the table would send the unused slots, which name world 0 and geom 0, to one
    element, a serialised atomic add each on a GPU."""
    n = geom.shape[0]
    slots = torch.arange(n, device=geom.device)
    counts = (slots < nacon) & (dist < 1e-3)
    size = nworld * ngeom
    spare = size + slots % _SPARE_SLOTS
    w = world.long().clamp(0, nworld - 1) * ngeom
    table = torch.zeros(size + _SPARE_SLOTS, dtype=torch.bool, device=geom.device)
    for col in range(2):
        g = geom[:, col].long().clamp(0, ngeom - 1)
        table.index_fill_(0, torch.where(counts, w + g, spare), True)
    return table[:size].view(nworld, ngeom)


class WarpSim:
    """Batched MuJoCo Warp simulation of one ``mujoco.MjModel``.

    Args:
        mjm: the compiled host model (its first keyframe, if any, is the initial state).
        cfg: sizes, device, decimation, graph capture.

    Torch views (zero copy, shape ``[nworld, ...]``): ``qpos``, ``qvel``, ``ctrl``, ``qacc``,
    ``actuator_force``, ``xpos``, ``xquat``, ``site_xpos``; per-world model fields in
    :attr:`model_fields` (``geom_friction``, ``geom_solref``, ``body_mass``, ``body_ipos``).
    """

    def __init__(self, mjm: mujoco.MjModel, cfg: SimConfig):
        self.cfg = cfg
        self.mjm = mjm
        self.nworld = int(cfg.nworld)
        self.decimation = int(cfg.decimation)
        self.device = torch.device(cfg.device)
        if self.device.type == "cuda" and not torch.cuda.is_available():
            raise RuntimeError(f"sim.device={cfg.device!r} but torch sees no CUDA device")
        wp.init()
        self.wp_device = wp.get_device(_wp_device(self.device))

        mjd = mujoco.MjData(mjm)
        if mjm.nkey:
            mujoco.mj_resetDataKeyframe(mjm, mjd, 0)
        mujoco.mj_forward(mjm, mjd)
        self.mjd = mjd

        with wp.ScopedDevice(self.wp_device):
            self.m = mjw.put_model(mjm, batch_sizes={f: self.nworld for f in BATCHED_FIELDS})
            # The menagerie's MJX settings run one solver iteration by design: do not print each time.
            self.m.opt.warn_overflow &= ~int(mjw.OverflowType.ITERATIONS | mjw.OverflowType.LS_ITERATIONS)
            self.d = mjw.put_data(mjm, mjd, nworld=self.nworld, nconmax=int(cfg.nconmax),
                                  njmax=int(cfg.njmax))
            self._reset_mask_wp = wp.zeros(self.nworld, dtype=bool)

        t = wp.to_torch
        d = self.d
        self.qpos = t(d.qpos)
        self.qvel = t(d.qvel)
        self.ctrl = t(d.ctrl)
        self.qacc = t(d.qacc)
        self.actuator_force = t(d.actuator_force)
        self.xpos = t(d.xpos)
        self.xquat = t(d.xquat)
        self.site_xpos = t(d.site_xpos)
        self.time = t(d.time)
        self.reset_mask = t(self._reset_mask_wp)
        self._contact_geom = t(d.contact.geom)
        self._contact_world = t(d.contact.worldid)
        self._contact_dist = t(d.contact.dist)
        self._nacon = t(d.nacon)
        self._overflow = t(d.overflow)
        self.model_fields = {f: t(getattr(self.m, f)) for f in BATCHED_FIELDS}
        self.default_model_fields = {k: v.clone() for k, v in self.model_fields.items()}
        # Initial state (keyframe 0) broadcast over worlds, for resets.
        self.init_qpos = torch.as_tensor(mjd.qpos, dtype=torch.float32, device=self.device)
        self.init_ctrl = torch.as_tensor(mjd.ctrl, dtype=torch.float32, device=self.device)

        self._torch_stream = self._wp_stream = None
        self._external = False  # True while torch captures the sim's work (external_capture)
        self._graphs: dict[str, object] = {}
        self._use_graph = bool(cfg.graph) and self.wp_device.is_cuda
        self._warm_up()

    # -- streams and graphs ------------------------------------------------------------------
    def _bind_stream(self):
        """The Warp wrapper of torch's current stream (CUDA), made once per stream change."""
        ts = torch.cuda.current_stream(self.device)
        # not ``ts != self._torch_stream`` alone: a torch stream compares unequal to nothing
        # with None (``ts != None`` is False), so the first call never bound torch's stream
        # and every launch went to Warp's own stream, unordered with torch's side streams
        if self._torch_stream is None or ts != self._torch_stream:
            self._torch_stream, self._wp_stream = ts, _warp_stream(ts)
        return self._wp_stream

    def _stream(self):
        """Warp work is queued on torch's current stream, so it orders with torch's work."""
        if self.wp_device.is_cuda:
            return wp.ScopedStream(self._bind_stream(), sync_enter=False)
        return wp.ScopedDevice(self.wp_device)

    def _physics(self):
        for _ in range(self.decimation):
            mjw.step(self.m, self.d)

    def _reset_worlds(self):
        mjw.reset_data(self.m, self.d, reset=self._reset_mask_wp)

    def _forward(self):
        mjw.forward(self.m, self.d)

    def _compile_parallel(self):
        """Compile the kernels of the physics pipeline on several threads.

        Warp compiles a module when it is first launched, one after the other; the Go2's pipeline
        needs about 56 on CUDA. Here each stage of the pipeline runs once on its own one-world copy
        of the data, each stage on a thread of a pool, so that native compiles (which Warp runs
        without the GIL) can overlap. On Warp's CPU device they were measured not to, hence the
        serial default there; the gain on CUDA is not yet measured. The results of these runs are
        thrown away; what stays is the compiled modules (in memory and in Warp's kernel cache),
        which the serial warm-up then finds. A stage that fails here is compiled by the warm-up
        instead.
        """
        workers = int(self.cfg.compile_workers)
        if workers == -1:
            workers = min(os.cpu_count() or 1, 16) if self.wp_device.is_cuda else 0
        if workers <= 1:
            return
        m, mjm, mjd, njmax, nconmax = self.m, self.mjm, self.mjd, int(self.cfg.njmax), int(self.cfg.nconmax)
        integrator = {int(mjw.IntegratorType.EULER): mjw.euler, int(mjw.IntegratorType.RK4): mjw.rungekutta4,
                      int(mjw.IntegratorType.IMPLICITFAST): mjw.implicit, int(mjw.IntegratorType.IMPLICIT): mjw.implicit}
        stages = [mjw.kinematics, mjw.com_pos, mjw.camlight, mjw.tendon, mjw.crb, mjw.factor_m, mjw.collision,
                  mjw.make_constraint, mjw.transmission, mjw.sensor_pos, mjw.energy_pos, mjw.fwd_velocity,
                  mjw.sensor_vel, mjw.energy_vel, mjw.fwd_actuation, mjw.fwd_acceleration, mjw.solve,
                  mjw.rne_postconstraint, mjw.sensor_acc, integrator.get(int(mjm.opt.integrator), mjw.euler),
                  lambda m_, d_: mjw.reset_data(m_, d_, reset=wp.ones(1, dtype=bool))]

        def run(stage):
            try:
                with wp.ScopedDevice(self.wp_device):
                    d = mjw.put_data(mjm, mjd, nworld=1, nconmax=nconmax, njmax=njmax)
                    stage(m, d)
                    wp.synchronize_device(self.wp_device)
            except Exception:  # noqa: BLE001 - the serial warm-up compiles (and reports) it
                pass

        with ThreadPoolExecutor(max_workers=workers) as pool:
            list(pool.map(run, stages))

    def _warm_up(self):
        """Run each entry point once (compiling its kernels), then capture graphs on CUDA."""
        self._fns = fns = {"physics": self._physics, "reset": self._reset_worlds, "forward": self._forward}
        self._compile_parallel()
        with wp.ScopedDevice(self.wp_device):
            for fn in fns.values():
                fn()
            if self._use_graph:
                self._capture(fns)
            wp.synchronize_device(self.wp_device)
        if self._graphs:
            self._check_graphs()
        # Leave the worlds in their initial state.
        self.reset_mask.fill_(True)
        self._run("reset")
        self.qpos.copy_(self.init_qpos.expand_as(self.qpos))
        self.ctrl.copy_(self.init_ctrl.expand_as(self.ctrl))
        self._run("forward")
        self.reset_mask.fill_(False)

    def _capture(self, fns):
        """Capture each entry point as a CUDA graph on a side stream (the legacy default stream
        cannot capture). The side stream is made Warp's current stream for the capture: Warp's
        launches (and mujoco_warp's) go to the current stream, so capturing any other stream
        would record nothing while the kernels ran eagerly. The graphs are launched on torch's
        stream later."""
        capture_stream = wp.Stream(self.wp_device)
        wp.synchronize_device(self.wp_device)
        with wp.ScopedStream(capture_stream, sync_enter=False):
            for name, fn in fns.items():
                try:
                    with wp.ScopedCapture(device=self.wp_device) as cap:
                        fn()
                    self._graphs[name] = cap.graph
                except Exception as err:  # pragma: no cover - depends on the driver
                    warnings.warn(f"CUDA graph capture of {name!r} failed ({err}); running it eagerly")
        wp.synchronize_device(self.wp_device)

    def _check_graphs(self):  # pragma: no cover - CUDA only
        """One host sync at start-up: the physics graph must advance time by ``decimation``
        steps and the reset graph must bring it back to 0 (an empty capture would do neither)."""
        t0 = self.time.clone()
        self._run("physics")
        advanced = torch.allclose(self.time - t0, torch.full_like(t0, self.dt), rtol=1e-4, atol=1e-6)
        self.reset_mask.fill_(True)
        self._run("reset")
        back = bool((self.time == 0).all())
        if not (advanced and back):
            warnings.warn(f"CUDA graphs of the physics ({'ok' if advanced else 'time did not advance'}) or the "
                          f"reset ({'ok' if back else 'time not reset'}) are wrong; running every entry point eagerly")
            self._graphs.clear()

    def _run(self, name: str):
        with self._stream():
            graph = self._graphs.get(name)
            # inside a capture of torch's (``siglona.rl.graphed``) the kernels themselves are
            # recorded: a graph cannot be launched into a capturing stream
            if graph is not None and not self._external:
                # on torch's current stream by name, not through Warp's notion of the current one
                wp.capture_launch(graph, stream=self._wp_stream)
            else:
                self._fns[name]()

    @staticmethod
    @contextlib.contextmanager
    def kernel_launches(sims):
        """Inside: every sim of ``sims`` runs its kernels (not its own Warp graphs) on torch's
        current stream, with the solver's loop as plain launches (``m.opt.graph_conditional``
        off): the work that :meth:`external_capture` records, run eagerly.

        The plain loop runs ``opt.iterations`` iterations whose kernels skip converged worlds: the
        menagerie Go2 has one iteration, so it does what the sim's own graph does."""
        conditional = {}
        try:
            for sim in sims:
                sim._external = True
                if id(sim.m.opt) not in conditional:
                    conditional[id(sim.m.opt)] = (sim.m.opt, sim.m.opt.graph_conditional)
                    sim.m.opt.graph_conditional = False
                if sim.wp_device.is_cuda:
                    sim._bind_stream()  # external_capture begins Warp's capture on it
            yield
        finally:
            for sim in sims:
                sim._external = False
            for opt, value in conditional.values():
                opt.graph_conditional = value

    @staticmethod
    @contextlib.contextmanager
    def external_capture(sims):
        """While torch captures a CUDA graph on its current stream: every sim of ``sims`` runs its
        kernels into that stream (:meth:`kernel_launches`; a graph cannot be launched into a
        capturing stream), and Warp knows of the capture (``wp.capture_begin(external=True)``),
        once per device.

        The solver's loop must be plain launches here. Its usual form, ``wp.capture_while``,
        pauses and resumes the stream's capture (``cudaStreamEndCapture``, then
        ``cudaStreamBeginCaptureToGraph``), which gives the capture a new id; torch's allocator
        puts a tensor into the graph's private pool only while the stream's capture id is the one
        of ``torch.cuda.graph``'s begin, so after the first solve every allocation of the captured
        step would come from the ordinary pool, memory that later code may reuse under the graph."""
        begun = []
        with WarpSim.kernel_launches(sims):
            try:
                for sim in sims:
                    if all(other.wp_device != sim.wp_device for other in begun):
                        wp.capture_begin(stream=sim._wp_stream, external=True)
                        begun.append(sim)
                yield
            except BaseException:
                for sim in begun:  # Warp's record of the capture ends; the error that ended it propagates
                    try:
                        wp.capture_end(stream=sim._wp_stream)
                    except Exception:  # noqa: BLE001 - the capture is broken already
                        pass
                raise
            else:
                for sim in begun:
                    # kept: Warp's record of the capture holds the modules the graph launches
                    sim._external_capture = wp.capture_end(stream=sim._wp_stream)

    # -- public API --------------------------------------------------------------------------
    @property
    def dt(self) -> float:
        """Control period: decimation x physics timestep."""
        return self.decimation * float(self.mjm.opt.timestep)

    def step(self):
        """Advance every world by ``decimation`` physics steps with the current ``ctrl``."""
        self._run("physics")

    def reset(self, mask: torch.Tensor, qpos: torch.Tensor, qvel: torch.Tensor | None = None,
              ctrl: torch.Tensor | None = None):
        """Reset the worlds where ``mask`` is True to ``qpos`` / ``qvel`` / ``ctrl`` ([nworld, ...]
        tensors; rows outside the mask are ignored) and recompute their kinematics.

        Works on device without a host sync: the mask is copied into the sim's own buffer and the
        reset graph clears only the masked worlds.
        """
        self.clear(mask)
        self.write_state(mask, qpos, qvel, ctrl)
        self._run("forward")

    def clear(self, mask: torch.Tensor):
        """The first part of ``reset``: the worlds in ``mask`` back to the model's defaults (the
        reset graph); then ``write_state`` and ``forward``."""
        self.reset_mask.copy_(mask)
        self._run("reset")

    def write_state(self, mask: torch.Tensor, qpos: torch.Tensor, qvel: torch.Tensor | None = None,
                    ctrl: torch.Tensor | None = None):
        """The state of ``reset`` written into the worlds of ``mask`` (torch only: compilable)."""
        m = mask.unsqueeze(-1)
        self.qpos.copy_(torch.where(m, qpos, self.qpos))
        if qvel is not None:
            self.qvel.copy_(torch.where(m, qvel, self.qvel))
        if ctrl is not None:
            self.ctrl.copy_(torch.where(m, ctrl, self.ctrl))

    def forward(self):
        """Recompute derived quantities (kinematics, contacts) for the current qpos / qvel."""
        self._run("forward")

    def diverged(self) -> torch.Tensor:
        """Worlds whose state is non-finite or exploding (bool [nworld]); computed on device."""
        bad = ~torch.isfinite(self.qpos).all(-1) | ~torch.isfinite(self.qvel).all(-1)
        return bad | (self.qvel.abs() > self.cfg.max_qvel).any(-1)

    def overflowed(self) -> torch.Tensor:
        """Worlds whose physics dropped constraint rows or contacts (``njmax`` or ``nconmax`` too
        small for the state) since the last call (bool [nworld]); computed on device. Reading
        clears MuJoCo Warp's per-world overflow flags, so each call covers the steps in between."""
        bad = (self._overflow & LOST_ROWS) != 0
        self._overflow.zero_()
        return bad

    def geom_contacts(self, geom_ids: torch.Tensor) -> torch.Tensor:
        """Per-world contact flags for the given geoms (bool [nworld, len(geom_ids)]): the active
        contacts of the whole batch (index < nacon, dist < 1e-3, the margin included) marked in a
        [nworld, ngeom] table on device (:func:`contact_table`)."""
        table = contact_table(self._contact_geom, self._contact_world, self._contact_dist, self._nacon[0],
                              self.nworld, self.mjm.ngeom)
        return table[:, geom_ids]

    def randomize(self, mask: torch.Tensor, **fields: torch.Tensor):
        """Write per-world model fields for the worlds in ``mask``: ``name=value`` with value of the
        field's shape [nworld, ...]; unknown names raise."""
        for name, value in fields.items():
            if name not in self.model_fields:
                raise KeyError(f"{name!r} is not a per-world model field; choose from {BATCHED_FIELDS}")
            dst = self.model_fields[name]
            shape = (-1,) + (1,) * (dst.dim() - 1)
            dst.copy_(torch.where(mask.view(shape), value.to(dst.dtype), dst))
