"""The ``jaxspark`` command.

    jaxspark --version | --help
    jaxspark scenes                                   list the registered scenes
    jaxspark run SCENE_OR_TOML [--n N] [--seed S] [--t-end T] [--n-steps K] [--set key=value ...]
                 [--out F.h5] [--frame-every K] [--checkpoint-every K] [--no-progress]
    jaxspark run --resume F.h5                        continue from F.h5's checkpoint
    jaxspark summary F.h5                             one JSON object on stdout
    jaxspark plot F.h5 --out DIR                      PNG figures
    jaxspark calibrate CONFIG.toml                    (fit rates to data; see examples/)

Exit codes: 0 done; 1 a run-time failure (with traceback: a bug); 2 bad input (one line on
stderr, no traceback); 128 + signal number when a run
was interrupted (Ctrl-C: 130, SIGTERM: 143) after writing its last frame and checkpoint.

The run driver protocol this command uses (``jaxspark.run``):
``iterate(scene, params, *, t_end=None, n_steps=None, chunk_steps=K, state=None, carry=None)``
yields chunk objects with attributes ``state`` (State at the chunk's end), ``observables``
({name: (T,) series} including ``step`` and ``time``, may be empty), ``dt`` (s, optional),
``done`` (bool), ``stop_reason`` (str or None) and ``carry`` (what resume needs besides the
state, a pytree; optional). The command writes the initial state first (frame 0); with
``state=`` (resume) the given state is not yielded again. Each chunk becomes one H5MD frame.
The scene's own stop criteria go in as ``stop=scene.make_stop()`` (when it has any).
A ``FloatingPointError`` raised by the driver (the NaN / Inf guard) ends the run with exit
code 1 and its one-line message, the last good frame and checkpoint kept.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import os
import signal
import sys
import time
from typing import Any, Optional, Sequence

from .validate import (
    ConfigError,
    check_choice,
    check_readable_file,
    check_writable_path,
    nearest,
    parse_assignment,
)

PROG = "jaxspark"

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_USAGE = 2


class _Interrupted(BaseException):  # like KeyboardInterrupt: no `except Exception` takes it
    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


# =============================================================================================
# argparse with one-line errors
# =============================================================================================

class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # noqa: D401 - argparse API
        sys.stderr.write(f"{self.prog}: error: {' '.join(message.split())} "
                         f"(see {self.prog} --help)\n")
        raise SystemExit(EXIT_USAGE)


def _int_at_least(lo: int, what: str):
    def parse(text: str) -> int:
        try:
            v = int(text, 10)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if v < lo:
            raise argparse.ArgumentTypeError(f"expected {what}, got {v}")
        return v
    return parse


def _positive_float(what: str):
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if not math.isfinite(v) or v <= 0:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        return v
    return parse


def _version() -> str:
    from ._version import __version__

    return __version__


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog=PROG, description="Differentiable SPH model-particle simulation of "
                "reactive charged-particle systems (electric discharges in gas), in JAX. SI units.")
    p.add_argument("--version", action="version", version=f"{PROG} {_version()}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    sub.add_parser("scenes", help="list the registered scenes",
                   description="List the registered scenes (jaxspark.scenes.names()).")

    r = sub.add_parser("run", help="run a scene and write an H5MD file",
                       description="Run a registered scene or a scene TOML file to its stop "
                       "criterion (or --t-end / --n-steps), writing frames, observables and "
                       "checkpoints to an H5MD file.")
    r.add_argument("scene", nargs="?", metavar="SCENE_OR_TOML",
                   help="a registered scene name (see `jaxspark scenes`) or a .toml scene file")
    r.add_argument("--n", type=_int_at_least(1, "an integer >= 1"), metavar="N",
                   help="number of model particles (scene override 'n')")
    r.add_argument("--seed", type=_int_at_least(0, "an integer >= 0"), metavar="S",
                   help="PRNG seed (scene override 'seed')")
    r.add_argument("--t-end", type=_positive_float("a time > 0 in seconds"), metavar="T",
                   help="stop at simulated time T [s] at the latest")
    r.add_argument("--n-steps", type=_int_at_least(1, "an integer >= 1"), metavar="K",
                   help="stop after K steps at the latest")
    r.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="scene override (TOML literal value; 'run.KEY' sets a run setting); "
                   "repeatable")
    r.add_argument("--out", metavar="F.h5", default=None,
                   help="output H5MD file; missing directories are created (default ./run.h5, "
                   "announced on stderr; with --resume: the resumed file)")
    r.add_argument("--force", action="store_true",
                   help="overwrite an existing output file (and its checkpoint)")
    r.add_argument("--resume", metavar="F.h5", default=None,
                   help="continue the run whose output is F.h5 from its checkpoint F.h5.ckpt")
    r.add_argument("--frame-every", type=_int_at_least(1, "an integer >= 1"), metavar="K",
                   default=None, help="steps between frames (default: the scene's chunk_steps)")
    r.add_argument("--checkpoint-every", type=_int_at_least(0, "an integer >= 0"), metavar="K",
                   default=None, help="steps between checkpoints (default: every frame; 0: only "
                   "at the end and on Ctrl-C / SIGTERM)")
    r.add_argument("--precision", choices=("float64", "float32"), default=None,
                   help="floating-point precision of the run (default float64)")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")

    s = sub.add_parser("summary", help="summarise a run (JSON; a table on a terminal)",
                       description="Summarise an H5MD run file: one JSON object on stdout (for "
                       "machines; the default when stdout is not a terminal) or a short table "
                       "(--pretty; the default on a terminal). Every key is described in "
                       "docs/summary.md.")
    fmt = s.add_mutually_exclusive_group()
    fmt.add_argument("--pretty", dest="pretty", action="store_true", default=None,
                     help="a short human-readable table")
    fmt.add_argument("--json", dest="pretty", action="store_false", help="one JSON object")
    s.add_argument("file", metavar="F.h5")

    pl = sub.add_parser("plot", help="write the figures of a run (PNG)",
                        description="Write the figures of a run file as PNG into DIR.")
    pl.add_argument("file", metavar="F.h5")
    pl.add_argument("--out", metavar="DIR", required=True, help="output directory")

    c = sub.add_parser("calibrate", help="fit parameters to reference data (jaxspark.calibrate)",
                       description="Calibrate scene parameters against reference data "
                       "(a TOML config: scene, data, params to fit, optimizer; see "
                       "examples/calibrate_avalanche.toml). Writes the loss and parameter "
                       "history and the fitted params with uncertainties to HDF5.")
    c.add_argument("config", metavar="CONFIG.toml")
    c.add_argument("--out-dir", metavar="DIR", default=".",
                   help="where the history and report go (relative [output] paths resolve here; "
                   "created if missing; default: the current directory)")
    return p


# =============================================================================================
# the scene registry (looked up in sys.modules at call time: tests install stand-ins)
# =============================================================================================

def _scenes():
    return importlib.import_module("jaxspark.scenes")


def scene_names() -> list[str]:
    """Registered scene names (jaxspark.scenes.names())."""
    return sorted(_scenes().names())


# =============================================================================================
# scene resolution
# =============================================================================================

def _looks_like_file(arg: str) -> bool:
    return arg.endswith(".toml") or os.sep in arg or os.path.isfile(arg)


def _set_nested(d: dict, dotted: str, value: Any) -> None:
    parts = dotted.split(".")
    for part in parts[:-1]:
        nxt = d.setdefault(part, {})
        if not isinstance(nxt, dict):
            raise ConfigError(f"--set {dotted}: {part!r} is not a table")
        d = nxt
    d[parts[-1]] = value


def resolve_spec(arg: Optional[str], args: argparse.Namespace,
                 base: Optional[dict] = None) -> dict[str, Any]:
    """Scene spec {"scene", "run", "overrides"} from SCENE_OR_TOML (or ``base``) + CLI flags."""
    from .toml_scene import RUN_KEYS, merge_spec, read_scene_toml, validate_scene_spec

    known = scene_names()
    if base is not None:
        spec = base
    elif arg is None:
        raise ConfigError("run: give a scene name or a .toml scene file "
                          "(or --resume F.h5); `jaxspark scenes` lists the scenes")
    elif _looks_like_file(arg):
        spec = read_scene_toml(arg)
    else:
        spec = {"scene": arg, "run": {}, "overrides": {}}
    name = spec["scene"]
    where = arg if (base is None and arg is not None and _looks_like_file(arg)) else ""
    if name not in known:
        check_choice("scene", name, known, where=where)
    overrides: dict[str, Any] = {}
    run: dict[str, Any] = {}
    for item in args.set:
        key, value = parse_assignment(item)
        if key.startswith("run."):
            run[key[4:]] = value
        else:
            _set_nested(overrides, key, value)
    if args.n is not None:
        overrides["n"] = args.n
    if args.seed is not None:
        overrides["seed"] = args.seed
    for key in ("t_end", "n_steps", "frame_every", "checkpoint_every", "precision"):
        v = getattr(args, key, None)
        if v is not None:
            run[key] = v
    merged = merge_spec(spec, run=run, overrides=overrides)
    for k in merged["run"]:
        if k not in RUN_KEYS:
            raise ConfigError(f"--set run.{k}: unknown run setting{_hint(k, RUN_KEYS)} "
                              f"(allowed: {', '.join(RUN_KEYS)})")
    return validate_scene_spec(merged, where=where or "scene", known_scenes=known,
                               defaults=dict(_scenes().defaults(name)))


def _hint(key: str, allowed) -> str:
    hit = nearest(key, allowed)
    return f"; did you mean {hit!r}?" if hit else ""


def build_scene(spec: dict[str, Any]):
    """jaxspark.scenes.get(name, **overrides) with its bad-input errors as ConfigError."""
    name = spec["scene"]
    try:
        return _scenes().get(name, **spec["overrides"])
    except ConfigError:
        raise
    except ValueError as exc:  # the project's bad-input error
        raise ConfigError(f"scene {name!r}: {exc}") from None


def _resolved_toml(spec: dict[str, Any], scene: Any) -> str:
    """The scene file that reproduces this run: scene, run, overrides, and (for reading only)
    the fully resolved scene (``scene.to_dict()``) under [resolved]."""
    from .toml_scene import dump_toml

    return dump_toml(dict(spec, resolved=scene.to_dict()))


def _scene_meta(scene: Any) -> dict[str, Any]:
    """Geometry, species names, charge numbers and box of a scene (H5MD writer arguments)."""
    return {"geometry": scene.geometry, "species_names": tuple(scene.species_names),
            "charge_numbers": [float(c) for c in scene.charge_numbers],
            "domain": [[float(lo), float(hi)] for lo, hi in scene.domain]}


# =============================================================================================
# run driver
# =============================================================================================

def iterate_chunks(scene, params, *, t_end, n_steps, chunk_steps, state=None, carry=None):
    """Chunks from jaxspark.run.iterate, with the scene's own stop criteria.

    ``n_steps`` counts from ``state`` (the steps still to take)."""
    kwargs: dict[str, Any] = {"t_end": t_end, "n_steps": n_steps}
    if chunk_steps is not None:
        kwargs["chunk_steps"] = chunk_steps
    if state is not None:
        kwargs["state"] = state
        kwargs["carry"] = carry
    stop = scene.make_stop()
    if stop is not None:  # e.g. the leader tip's steady state
        kwargs["stop"] = stop
    yield from importlib.import_module("jaxspark.run").iterate(scene, params, **kwargs)


def _to_host_series(obs: Any) -> dict[str, Any]:
    import jax
    import numpy as np

    if not obs:
        return {}
    host = jax.device_get(dict(obs))
    return {k: np.asarray(v) for k, v in host.items()}


class _Progress:
    """tqdm bar over simulated time (or steps): t, dt, steps/s, ETA (shown after 2 s)."""

    def __init__(self, *, t_end: Optional[float], n_steps: Optional[int], disable: bool,
                 t0: float = 0.0, step0: int = 0):
        from tqdm.auto import tqdm

        self.by_time = t_end is not None
        self.total = t_end if self.by_time else n_steps
        self.t_wall0 = time.perf_counter()
        self.step0 = step0
        fmt = ("{desc}{percentage:3.0f}%|{bar}| t={n:.3g}/{total:.3g} s "
               "[{elapsed}<{remaining}{postfix}]") if self.by_time else None
        self.bar = tqdm(total=self.total, initial=t0 if self.by_time else step0,
                        desc="jaxspark run ", disable=True if disable else None, delay=2.0,
                        bar_format=fmt, unit="step" if not self.by_time else "s",
                        dynamic_ncols=True, file=sys.stderr, leave=True)

    def update(self, t: float, step: int, dt: Optional[float]) -> None:
        rate = (step - self.step0) / max(time.perf_counter() - self.t_wall0, 1e-9)
        post = {"steps/s": f"{rate:.3g}", "step": step}
        if dt is not None:
            post["dt"] = f"{float(dt):.3g} s"
        self.bar.set_postfix(post, refresh=False)
        target = t if self.by_time else step
        if self.total is not None:
            target = min(target, self.total)
        self.bar.update(target - self.bar.n)

    def close(self) -> None:
        self.bar.close()


class _SignalGate:
    """SIGINT / SIGTERM raise _Interrupted, except while ``deferring`` (from the moment the
    initial state exists until frame 0 and its checkpoint are on disk): then the signal is
    remembered and raised by ``resume()``, so an interrupted run always leaves a file."""

    def __init__(self):
        self.deferring = False
        self.pending: Optional[int] = None

    def handler(self, signum, frame):  # noqa: ARG002
        if self.deferring:
            self.pending = self.pending or signum
            return
        raise _Interrupted(signum)

    def resume(self) -> None:
        self.deferring = False
        if self.pending is not None:
            raise _Interrupted(self.pending)


def _install_signal_handlers(handler=None):
    if handler is None:
        def handler(signum, frame):  # noqa: ARG001
            raise _Interrupted(signum)

    old = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            old[sig] = signal.signal(sig, handler)
        except ValueError:  # not the main thread
            pass
    return old


def _restore_signal_handlers(old) -> None:
    for sig, h in old.items():
        signal.signal(sig, h)


def _prepare_resume(args: argparse.Namespace):
    """(resume info, spec) for ``run --resume F.h5``; ConfigError for conflicting flags."""
    from . import io as jio
    from .toml_scene import loads_scene_toml

    check_readable_file("--resume", args.resume)
    if args.out is not None and os.path.abspath(args.out) != os.path.abspath(args.resume):
        raise ConfigError(f"--out: with --resume the output is the resumed file "
                          f"{args.resume!r}, got {args.out!r}")
    if args.n is not None or args.seed is not None or args.set or args.precision is not None:
        raise ConfigError("--resume: --n, --seed, --set and --precision cannot change a "
                          "resumed run")
    import jax

    # x64 on while the checkpoint is loaded: float64 arrays must not be cut to float32
    jax.config.update("jax_enable_x64", True)
    try:
        info = jio.resume(args.resume)
    except ValueError as exc:
        raise ConfigError(f"--resume: {exc}") from None
    try:
        base = loads_scene_toml(info.scene_toml, where=f"{args.resume}:parameters")
        if args.scene is not None and not _looks_like_file(args.scene) \
                and args.scene != base["scene"]:
            raise ConfigError(f"run: scene {args.scene!r} does not match the resumed run's "
                              f"scene {base['scene']!r}")
        spec = resolve_spec(None, args, base=base)
    except BaseException:
        info.writer.close()
        raise
    return info, spec


def _new_output(name: str, path: str, *, force: bool) -> str:
    """``path`` of a new run file: missing directories created; ConfigError if it exists
    (unless ``force``: then it and its checkpoint are removed)."""
    from . import io as jio

    p = os.fspath(path)
    if p and not os.path.isdir(p) and os.path.exists(p) and not force:
        raise ConfigError(f"{name}: {p!r} exists; pass --force to overwrite it "
                          f"(or --resume {p} to continue it)")
    parent = os.path.dirname(os.path.abspath(p)) if p else ""
    if p and not os.path.isdir(p) and not os.path.isdir(parent):
        try:
            os.makedirs(parent, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"{name}: cannot create directory {parent!r}: {exc.strerror}") from None
    p = check_writable_path(name, p)
    if force:
        for old in (p, jio.checkpoint_path(p)):
            if os.path.isfile(old):
                os.remove(old)
    return p


def cmd_run(args: argparse.Namespace) -> int:
    from . import io as jio

    resume_info = None
    if args.resume is not None:
        resume_info, spec = _prepare_resume(args)
        out = args.resume
    else:
        out = _new_output("--out", args.out or "run.h5", force=args.force)
        spec = resolve_spec(args.scene, args)
        if args.out is None:
            print(f"{PROG} run: writing {os.path.abspath(out)} (no --out given)", file=sys.stderr,
                  flush=True)
    writer = resume_info.writer if resume_info is not None else None

    def phase(text: str) -> None:  # one line per start-up phase, on a terminal or not
        if not args.no_progress:
            print(f"{PROG} run: [{text}]", file=sys.stderr, flush=True)

    phase(f"building scene {spec['scene']!r}" + (f" (resuming {out})" if resume_info else ""))
    import jax

    # before any array exists: float64 unless the scene file / flag asks for float32
    spec["run"].setdefault("precision", "float64")
    jax.config.update("jax_enable_x64", spec["run"]["precision"] == "float64")
    gate = _SignalGate()
    old_handlers = _install_signal_handlers(gate.handler)
    try:
        check_writable_path("checkpoint", jio.checkpoint_path(out))
        scene = build_scene(spec)
        params = scene.default_params()
        if resume_info is not None:
            state0, carry0 = resume_info.checkpoint.state, resume_info.checkpoint.extra
            scene_toml = resume_info.scene_toml
        else:
            scene_toml = _resolved_toml(spec, scene)
            carry0 = None
            phase("building the initial state")
            try:
                state0 = scene.initial_state()
            except ValueError as exc:
                raise ConfigError(f"scene {spec['scene']!r}: {exc}") from None
        gate.deferring = True  # a Ctrl-C from here waits until frame 0 is written
    except BaseException:
        _restore_signal_handlers(old_handlers)
        if writer is not None:
            writer.close()
        raise

    run_cfg = spec["run"]
    t_end = run_cfg.get("t_end")
    n_steps = run_cfg.get("n_steps")  # total steps of the run, from step 0
    frame_every = run_cfg.get("frame_every")
    ckpt_every = run_cfg.get("checkpoint_every")
    if t_end is None and n_steps is None:
        t_end = scene.t_end
    step0 = int(state0.step)
    t0 = float(state0.time)
    if resume_info is not None:
        done_before = bool(writer.run_info.get("completed", False))
        if done_before or (n_steps is not None and step0 >= n_steps) or (
                t_end is not None and t0 >= t_end * (1 - 1e-12)):
            writer.close()
            _restore_signal_handlers(old_handlers)
            print(f"{PROG}: {out} is already complete (t = {t0:.4g} s, step {step0}); "
                  "nothing to resume", file=sys.stderr)
            return EXIT_OK
    units = dict(importlib.import_module("jaxspark.run").OBSERVABLE_UNITS)
    units.update(getattr(scene, "observable_units", {}))  # the scene's own observers' units

    progress = _Progress(t_end=t_end, n_steps=n_steps, disable=args.no_progress,
                         t0=t0, step0=step0)
    wall0 = time.perf_counter()
    prev_wall = 0.0
    if resume_info is not None:
        prev_wall = float(resume_info.checkpoint.meta.get("wall_time_s", 0.0))
    last_state = last_carry = None  # the last frame written and its carry
    last_ckpt_step: Optional[int] = step0 if resume_info is not None else None
    stop_reason = None
    interrupted: Optional[int] = None
    failure: Optional[Exception] = None

    def checkpoint(state, carry) -> None:
        nonlocal last_ckpt_step
        meta = {"scene_toml": scene_toml, "h5md": os.path.basename(out),
                "run_id": getattr(writer, "run_id", None),
                "wall_time_s": prev_wall + time.perf_counter() - wall0}
        jio.save_checkpoint(jio.checkpoint_path(out), state, carry, meta=meta)
        last_ckpt_step = int(state.step)

    def write(state, observables) -> None:
        nonlocal writer
        if writer is None:
            writer = jio.H5MDWriter(out, n_particles=int(state.positions.shape[0]),
                                    scene_toml=scene_toml, observable_units=units,
                                    **_scene_meta(scene))
        obs = _to_host_series(observables)
        if obs:
            writer.append_observable_series(obs, flush=False)
        writer.append(state)

    try:
        try:
            if resume_info is None:  # frame 0: the initial state
                write(state0, None)
                last_state = state0
                checkpoint(state0, None)
            gate.resume()  # a Ctrl-C that came while frame 0 was being written ends the run here
            remaining = None if n_steps is None else n_steps - step0
            phase(f"compiling the step (the first frame includes it); Ctrl-C stops, "
                  f"`jaxspark run --resume {out}` continues")
            first = True
            chunks = iterate_chunks(scene, params, t_end=t_end, n_steps=remaining,
                                    chunk_steps=frame_every, state=state0, carry=carry0)
            for chunk in chunks:
                if first:
                    first = False
                    phase(f"stepping (first frame after {time.perf_counter() - wall0:.1f} s)")
                write(chunk.state, chunk.observables)
                last_state, last_carry = chunk.state, chunk.carry
                step = int(chunk.state.step)
                progress.update(float(chunk.state.time), step, chunk.dt)
                if ckpt_every is None or last_ckpt_step is None or (
                        ckpt_every > 0 and step - last_ckpt_step >= ckpt_every):
                    checkpoint(chunk.state, chunk.carry)
                if chunk.done:
                    stop_reason = chunk.stop_reason
                    break
        except (_Interrupted, KeyboardInterrupt) as exc:
            interrupted = exc.signum if isinstance(exc, _Interrupted) else int(signal.SIGINT)
        except Exception as exc:
            failure = exc
            stop_reason = f"error: {type(exc).__name__}: {' '.join(str(exc).split())}"
        # the end, an interrupt or a failure: the last good frame is in the file; checkpoint
        # it and record why the run ended (a second Ctrl-C does not cut this short)
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        if last_state is not None and int(last_state.step) != last_ckpt_step:
            checkpoint(last_state, last_carry)
        if writer is not None:
            if interrupted is not None:
                stop_reason = f"interrupted ({signal.Signals(interrupted).name})"
            writer.set_run_info(stop_reason=stop_reason or "unknown",
                                wall_time_s=prev_wall + time.perf_counter() - wall0,
                                completed=interrupted is None and failure is None,
                                final_step=int(last_state.step) if last_state is not None
                                else step0)
            if interrupted is None and failure is None and last_state is not None:
                writer.close()  # reopened by store_frame_summary
                store_frame_summary(out)
    finally:
        progress.close()
        if writer is not None:
            writer.close()
        _restore_signal_handlers(old_handlers)

    if failure is not None:
        if last_state is not None:
            print(f"{PROG}: the run stopped at t = {float(last_state.time):.4g} s, step "
                  f"{int(last_state.step)} (last good frame and checkpoint in {out})",
                  file=sys.stderr)
        if isinstance(failure, (FloatingPointError, ConfigError)):
            # a NaN/Inf guard or a bad input found while running: one line, no traceback
            print(f"{PROG} run: error: {' '.join(str(failure).split())}", file=sys.stderr)
            return EXIT_USAGE if isinstance(failure, ConfigError) else EXIT_FAILURE
        raise failure
    if last_state is None and interrupted is not None:  # a resumed run, before its next frame
        print(f"{PROG}: interrupted at t = {t0:.4g} s, step {step0} before a new frame; {out} "
              f"is as it was; continue with: jaxspark run --resume {out}", file=sys.stderr)
        return 128 + interrupted
    if last_state is None:
        print(f"{PROG}: no frame was produced", file=sys.stderr)
        return EXIT_FAILURE
    where = f"t = {float(last_state.time):.4g} s, step {int(last_state.step)}"
    if interrupted is not None:
        print(f"{PROG}: interrupted at {where}; last frame and checkpoint written to {out}; "
              f"continue with: jaxspark run --resume {out}", file=sys.stderr)
        return 128 + interrupted
    print(f"{PROG}: done at {where} (stop: {stop_reason or 'unknown'}, "
          f"wall {time.perf_counter() - wall0:.1f} s); wrote {out}", file=sys.stderr)
    return EXIT_OK


# =============================================================================================
# scenes / summary / plot / calibrate
# =============================================================================================

def cmd_scenes(args: argparse.Namespace) -> int:  # noqa: ARG001
    names = scene_names()
    if not names:
        print(f"{PROG}: no scenes are registered yet", file=sys.stderr)
        return EXIT_USAGE
    for name in names:
        line = name
        text = _scenes().describe(name)
        if text:
            line = f"{name:<20s} {text.strip().splitlines()[0]}"
        print(line)
    return EXIT_OK


def _json_safe(x: Any) -> Any:
    import numpy as np

    if isinstance(x, dict):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if hasattr(x, "shape") and hasattr(x, "dtype") and not isinstance(x, np.generic):
        x = np.asarray(x)
        return _json_safe(x.tolist()) if x.ndim else _json_safe(x.item())
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def file_summary(traj) -> dict[str, Any]:
    """Quantities computable from the file alone (SI, with the CGS twins the paper uses)."""
    import tomllib

    import numpy as np

    from .units import m_to_cm

    out: dict[str, Any] = {"file": traj.path}
    try:
        scene = tomllib.loads(traj.scene_toml).get("scene") if traj.scene_toml else None
    except tomllib.TOMLDecodeError:
        scene = None
    out.update(scene=scene, geometry=traj.geometry, n_particles=traj.n_particles,
               n_frames=traj.n_frames)
    info = traj.run_info
    out["stop_reason"] = info.get("stop_reason")
    out["wall_time_s"] = info.get("wall_time_s")
    out["completed"] = info.get("completed")
    if traj.n_frames:
        p = traj.particles
        alive = p["alive"][-1] if "alive" in p else np.ones(traj.n_particles, bool)
        out["final_step"] = int(traj.step[-1])
        out["final_time_s"] = float(traj.time[-1])
        out["n_alive"] = int(alive.sum())
        if "velocity" in p:
            speed = np.linalg.norm(p["velocity"][-1], axis=-1)
            vmax = float(speed[alive].max()) if alive.any() else 0.0
            out["max_speed_m_s"] = vmax
            out["max_speed_cm_s"] = float(m_to_cm(vmax))
            speeds_all = np.linalg.norm(p["velocity"], axis=-1)
            if "alive" in p:
                speeds_all = np.where(p["alive"], speeds_all, 0.0)
            out["max_speed_any_frame_m_s"] = float(speeds_all.max())
        if "charge" in p:
            out["total_charge_C"] = float(np.sum(np.where(alive, p["charge"][-1], 0.0)))
        if "alive" in p and traj.n_frames > 1:
            # steps a particle lived: last frame alive minus first frame alive (frame resolution)
            a = p["alive"]
            ever = a.any(axis=0)
            first = np.argmax(a, axis=0)
            lastf = a.shape[0] - 1 - np.argmax(a[::-1], axis=0)
            lived = traj.step[lastf] - traj.step[first]
            out["mean_steps_per_particle"] = float(lived[ever].mean()) if ever.any() else 0.0
        elif traj.n_frames:
            out["mean_steps_per_particle"] = float(traj.step[-1] - traj.step[0])
    out.update(_power_and_ledgers(traj))
    if traj.observables:
        out["observables_final"] = {
            name: (ts.value[-1] if ts.value.shape[0] else None)
            for name, ts in traj.observables.items()}
        out["observable_units"] = {name: ts.unit for name, ts in traj.observables.items()}
    return out


def _power_and_ledgers(traj) -> dict[str, Any]:
    """Total power, power balance and the energy / charge ledgers from the run's observables
    (names of jaxspark.run: power, collisional_loss, ledger_residual, ledger_scale, charge,
    outflow_charge, chemistry_counts)."""
    import numpy as np

    from .units import ELEMENTARY_CHARGE, w_to_erg_per_s

    obs = traj.observables
    out: dict[str, Any] = {}

    def last(name):
        ts = obs.get(name)
        return None if ts is None or ts.value.shape[0] == 0 else np.asarray(ts.value[-1])

    power, loss = last("power"), last("collisional_loss")
    if power is not None:
        out["total_power_W"] = float(power)
        out["total_power_erg_s"] = float(w_to_erg_per_s(float(power)))
    if loss is not None:
        out["collisional_loss_W"] = float(loss)
    if power is not None and loss is not None and float(power) != 0.0:
        out["power_balance_rel"] = abs(float(power) - float(loss)) / abs(float(power))
    res, scale = last("ledger_residual"), last("ledger_scale")
    if res is not None:
        rel = abs(float(res)) / float(scale) if scale is not None and float(scale) > 0 else None
        out["energy_ledger"] = {"residual_J": float(res),
                                "scale_J": None if scale is None else float(scale),
                                "relative_residual": rel}
    # charge: final = initial + created - outflow, per species; initial from frame 0
    charge, outflow, chem = last("charge"), last("outflow_charge"), last("chemistry_counts")
    p = traj.particles
    if (charge is not None and outflow is not None and chem is not None
            and traj.charge_numbers is not None and traj.n_frames and int(traj.step[0]) == 0
            and "charge" in p and "species" in p):
        z = np.asarray(traj.charge_numbers, dtype=float)
        alive0 = p["alive"][0] if "alive" in p else np.ones(traj.n_particles, bool)
        spc0 = p["species"][0].astype(int)
        initial = np.array([np.sum(np.where(alive0 & (spc0 == s), p["charge"][0], 0.0))
                            for s in range(z.size)])
        created = ELEMENTARY_CHARGE * z * np.asarray(chem, dtype=float)
        final = np.asarray(charge, dtype=float)
        outflow = np.asarray(outflow, dtype=float)
        residual = float(np.sum(final - initial - created + outflow))
        # scale by the particles' total |Q| too: a signed net-charge species sums to ~0
        scale = float(np.sum(np.abs(initial) + np.abs(created) + np.abs(outflow) + np.abs(final))
                      + np.sum(np.abs(np.where(alive0, p["charge"][0], 0.0))))
        out["charge_ledger"] = {
            "initial_C": float(initial.sum()), "created_C": float(created.sum()),
            "outflow_C": float(outflow.sum()), "final_C": float(final.sum()),
            "residual_C": residual,
            "relative_residual": abs(residual) / scale if scale > 0 else 0.0}
    return out


def store_frame_summary(path: str) -> None:
    """Store ``jaxspark.diagnostics.summary`` of the file's last frame in the file (run_info
    ``readback.SUMMARY_KEY`` / ``SUMMARY_STEP_KEY``): ``jaxspark summary`` then reads it back
    with h5py and numpy only, without JAX or a compile. A failure is one line on stderr (the
    summary then computes it)."""
    from . import io as jio
    from .readback import SUMMARY_KEY, SUMMARY_STEP_KEY

    try:
        traj = jio.read_h5md(path)
        if not traj.n_frames:
            return
        values = importlib.import_module("jaxspark.diagnostics").summary(traj)
        with jio.H5MDWriter.reopen(path) as w:
            w.set_run_info(**{SUMMARY_KEY: json.dumps(_json_safe(dict(values or {}))),
                              SUMMARY_STEP_KEY: int(traj.step[-1])})
    except Exception as exc:  # noqa: BLE001 - reported, not hidden; the run itself succeeded
        print(f"{PROG}: could not store the frame summary in {path} ({type(exc).__name__}: "
              f"{' '.join(str(exc).split())}); `jaxspark summary` will compute it",
              file=sys.stderr)


def cmd_summary(args: argparse.Namespace) -> int:
    from . import io as jio
    from .readback import stored_summary

    path = check_readable_file("summary", args.file)
    try:
        traj = jio.read_h5md(path)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    out = file_summary(traj)
    status = EXIT_OK
    stored = stored_summary(traj)
    if stored is not None:  # written by the run: no JAX, no compile
        out.update(stored)
    elif traj.n_frames:
        print(f"{PROG} summary: {path} holds no stored summary of its last frame (an older "
              "file or an unfinished run); computing it with JAX", file=sys.stderr)
    if stored is None:
        diagnostics = importlib.import_module("jaxspark.diagnostics")
        try:
            out.update(dict(diagnostics.summary(traj) or {}))
        except Exception as exc:  # noqa: BLE001 - reported, not hidden
            out["diagnostics_error"] = f"{type(exc).__name__}: {exc}"
            print(f"{PROG}: diagnostics.summary failed: {type(exc).__name__}: {exc}",
                  file=sys.stderr)
            status = EXIT_FAILURE
    pretty = args.pretty if args.pretty is not None else sys.stdout.isatty()
    if pretty:
        print(summary_table(_json_safe(out)))
    else:
        print(json.dumps(_json_safe(out), sort_keys=False))
    return status


def summary_table(summary: dict, width: int = 34) -> str:
    """The summary as ``key  value`` lines: nested blocks as dotted keys, numbers to 4 digits,
    per-species lists inline; the long observables_final / observable_units blocks as one
    ``observable = value unit`` line each."""
    units = summary.get("observable_units") or {}
    lines = []

    def fmt(v):
        if isinstance(v, float):
            return f"{v:.4g}"
        if isinstance(v, list):
            return "[" + ", ".join(fmt(x) for x in v) + "]"
        return str(v)

    def walk(prefix, d):
        for k, v in d.items():
            if k in ("observables_final", "observable_units"):
                continue
            key = f"{prefix}{k}"
            if isinstance(v, dict):
                walk(key + ".", v)
            else:
                lines.append(f"{key:<{width}} {fmt(v)}")

    walk("", summary)
    finals = summary.get("observables_final") or {}
    if finals:
        lines.append("final observables:")
        for k, v in finals.items():
            lines.append(f"  {k:<{width - 2}} {fmt(v)} {units.get(k) or ''}".rstrip())
    return "\n".join(lines)


def cmd_plot(args: argparse.Namespace) -> int:
    from . import io as jio

    path = check_readable_file("plot", args.file)
    out_dir = args.out
    if os.path.exists(out_dir) and not os.path.isdir(out_dir):
        raise ConfigError(f"--out: {out_dir!r} exists and is not a directory")
    try:
        traj = jio.read_h5md(path)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    try:
        os.makedirs(out_dir, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--out: cannot create directory {out_dir!r}: {exc.strerror}") from None
    if not os.access(out_dir, os.W_OK):
        raise ConfigError(f"--out: directory {out_dir!r} is not writable")
    try:
        written = importlib.import_module("jaxspark.plot").plot_run(traj, out_dir)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    for p in written or []:
        print(p)
    return EXIT_OK


def cmd_calibrate(args: argparse.Namespace) -> int:
    """Fit parameters to data as CONFIG.toml says (jaxspark.calibrate.calibrate_from_config)."""
    check_readable_file("calibrate", args.config)
    from . import calibrate as _calibrate

    try:
        out_dir = os.path.abspath(args.out_dir)
        os.makedirs(out_dir, exist_ok=True)

        def announce(history, report):
            where = f"history to {history}" + (f", report to {report}" if report else "")
            print(f"jaxspark calibrate: writing {where}", file=sys.stderr, flush=True)

        result = _calibrate.calibrate_from_config(args.config, out_dir=out_dir, announce=announce)
    except ConfigError:
        raise
    except ValueError as exc:
        raise ConfigError(str(exc).splitlines()[0]) from None
    if isinstance(result, dict):
        print(json.dumps(result, default=lambda o: o.tolist() if hasattr(o, 'tolist') else str(o)))
    return EXIT_OK


_COMMANDS = {"run": cmd_run, "scenes": cmd_scenes, "summary": cmd_summary, "plot": cmd_plot,
             "calibrate": cmd_calibrate}


_NUMBER_FLAGS = ("--t-end", "--n", "--seed", "--n-steps", "--frame-every", "--checkpoint-every")


def _join_negative_numbers(argv: Sequence[str]) -> list:
    """``--flag -1e-9`` -> ``--flag=-1e-9``, so argparse reports the value's problem ("expected a
    time > 0") instead of "expected one argument" (it takes -1e-9 for an option)."""
    out = list(argv)
    for i in range(len(out) - 1, 0, -1):
        prev, tok = out[i - 1], out[i]
        if prev in _NUMBER_FLAGS and tok.startswith("-") and len(tok) > 1:
            try:
                float(tok)
            except ValueError:
                continue
            out[i - 1:i + 1] = [f"{prev}={tok}"]
    return out


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of the ``jaxspark`` console script; returns the exit code. Called with
    ``argv=None`` (the process's own command line), an interrupted command ends the process
    at once with its exit code (130 / 143) after flushing: an interrupt inside XLA compilation
    can leave compiler threads that crash the interpreter's normal shutdown."""
    code = _main(argv)
    if argv is None and code in (128 + int(signal.SIGINT), 128 + int(signal.SIGTERM)):
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


def _main(argv: Optional[Sequence[str]]) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(_join_negative_numbers(sys.argv[1:] if argv is None else argv))
    except SystemExit as exc:  # --help, --version, usage errors
        return int(exc.code) if isinstance(exc.code, int) else (0 if exc.code is None else 2)
    if args.command is None:
        parser.print_help(sys.stderr)
        return EXIT_USAGE
    try:
        return _COMMANDS[args.command](args)
    except ConfigError as exc:
        print(f"{PROG} {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except (KeyboardInterrupt, _Interrupted) as exc:  # before a run's own handler (or not a run)
        signum = exc.signum if isinstance(exc, _Interrupted) else int(signal.SIGINT)
        print(f"{PROG} {args.command}: interrupted ({signal.Signals(signum).name}) before "
              "anything was written", file=sys.stderr)
        return 128 + signum


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
