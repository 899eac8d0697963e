"""The `jaxspark` command: help/version, bad input (exit 2, one line, no traceback), run -> H5MD,
summary JSON, Ctrl-C / SIGTERM, SIGKILL + --resume bit-identical to an uninterrupted run.

The scene registry and the run driver are stand-ins installed in sys.modules (``fakes``):
they follow the protocols jaxspark.cli documents (scenes.names/get/defaults/describe,
run.iterate) with a tiny deterministic random-walk so these tests do not depend on the
physics modules.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
import types

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxspark import cli, io
from jaxspark.state import make_state
from jaxspark.validate import ConfigError, check_overrides

TESTS = os.path.dirname(os.path.abspath(__file__))
STORE_FRAME_SUMMARY = cli.store_frame_summary
EXAMPLE_CALIBRATION = os.path.join(TESTS, "..", "examples", "calibrate_avalanche.toml")


# =============================================================================================
# stand-in scene registry and run driver
# =============================================================================================

@dataclasses.dataclass(frozen=True)
class FakeScene:
    name: str
    n: int
    seed: int
    speed: float
    sleep: float
    geometry: str = "3d"
    species_names: tuple = ("e", "ion")
    charge_numbers: tuple = (-1, 1)
    domain: tuple = ((0.0, 1.0), (0.0, 1.0), (0.0, 1.0))
    t_end: float = 2e-8
    chunk_steps: int = 5

    def default_params(self):
        return {"speed": jnp.asarray(self.speed)}

    def initial_state(self):
        rng = np.random.default_rng(self.seed)
        return make_state(rng.random((self.n, 3)), rng.normal(size=self.n), geometry="3d",
                          species=rng.integers(0, 2, self.n), key=jax.random.PRNGKey(self.seed))

    def to_dict(self):
        return dataclasses.asdict(self)

    def make_stop(self):
        return None  # no stop criteria of its own: the run ends at t_end / n_steps


def _builder(*, n: int = 8, seed: int = 0, speed: float = 1.0, sleep: float = 0.0,
             bad: bool = False):
    """A random walk for the CLI tests."""
    if n > 10_000:
        raise ValueError(f"n: got {n}; expected at most 10000 for this scene")
    return FakeScene("walk", n, seed, speed, sleep)


_FAKE_DEFAULTS = {"n": 8, "seed": 0, "speed": 1.0, "sleep": 0.0, "bad": False}


def _fake_scenes_module():
    from jaxspark.validate import check_choice

    m = types.ModuleType("jaxspark.scenes")
    m.names = lambda: ["walk", "walk-fast"]
    m.defaults = lambda name: dict(_FAKE_DEFAULTS)
    m.describe = lambda name: "A random walk for the CLI tests."

    def get(name, **overrides):
        check_choice("scene", name, m.names())
        return _builder(**check_overrides(overrides, _FAKE_DEFAULTS, where=f"scene {name!r}"))

    m.get = get
    return m


@jax.jit
def _step(state, dt, speed):
    k1, k2 = jax.random.split(state.key)
    v = state.velocities + speed * jax.random.normal(k1, state.velocities.shape)
    return state._replace(positions=state.positions + v * dt, velocities=v,
                          time=state.time + dt, step=state.step + 1, key=k2), dt * 1.01


class FakeChunk(types.SimpleNamespace):
    pass


def _iterate(scene, params, *, t_end=None, n_steps=None, chunk_steps=None, state=None,
             carry=None):
    """Like jaxspark.run.iterate: never yields the state it starts from; n_steps counts
    from it; carry None = a fresh start."""
    chunk_steps = chunk_steps or scene.chunk_steps
    if state is None:
        state = scene.initial_state()
    if carry is None:
        carry = {"dt": jnp.asarray(1e-9)}
    dt = carry["dt"]
    step_stop = None if n_steps is None else int(state.step) + n_steps
    while True:
        steps, times, speeds = [], [], []
        reason = None
        for _ in range(chunk_steps):
            state, dt = _step(state, dt, params["speed"])
            steps.append(int(state.step))
            times.append(float(state.time))
            speeds.append(float(jnp.mean(jnp.linalg.norm(state.velocities, axis=1))))
            if t_end is not None and float(state.time) >= t_end:
                reason = "t_end"
            if step_stop is not None and int(state.step) >= step_stop:
                reason = "n_steps"
            if reason:
                break
        if scene.sleep:
            time.sleep(scene.sleep)
        yield FakeChunk(state=state, observables={"step": np.array(steps), "time": np.array(times),
                                                  "mean_speed": np.array(speeds)},
                        dt=float(dt), done=reason is not None, stop_reason=reason,
                        carry={"dt": dt})
        if reason:
            return


def install_fakes(modules=None):
    """Put the stand-ins in sys.modules (modules: a dict to record the previous entries)."""
    run = types.ModuleType("jaxspark.run")
    run.iterate = _iterate
    run.OBSERVABLE_UNITS = {}
    new = {"jaxspark.scenes": _fake_scenes_module(), "jaxspark.run": run}
    for k, v in new.items():
        if modules is not None:
            modules[k] = sys.modules.get(k)
        sys.modules[k] = v


def fake_main(argv):
    """Entry point for subprocess tests: the real CLI with the stand-ins installed."""
    install_fakes()
    return cli.main(argv)


@pytest.fixture
def fakes(monkeypatch):
    run = types.ModuleType("jaxspark.run")
    run.iterate = _iterate
    run.OBSERVABLE_UNITS = {}
    monkeypatch.setitem(sys.modules, "jaxspark.scenes", _fake_scenes_module())
    monkeypatch.setitem(sys.modules, "jaxspark.run", run)
    # a completed run's frame summary (a JAX compile) only where a test asks for it
    monkeypatch.setattr(cli, "store_frame_summary", lambda path: None)
    return run


def run_cli(argv, capsys):
    code = cli.main(argv)
    out, err = capsys.readouterr()
    return code, out, err


def is_phase(line: str) -> bool:
    """A start-up phase line of `jaxspark run` (progress, not part of an error message)."""
    return line.startswith("jaxspark run: [") and line.rstrip().endswith("]")


def assert_usage_error(code, err, *fragments):
    assert code == 2, err
    lines = [ln for ln in err.splitlines() if ln.strip() and not is_phase(ln)]
    assert len(lines) == 1, err  # one line ...
    assert "Traceback" not in err  # ... and no traceback
    for frag in fragments:
        assert frag in lines[0], (frag, lines[0])


# =============================================================================================
# help, version, scenes
# =============================================================================================

def test_version_and_help(capsys):
    from jaxspark import __version__

    code, out, _ = run_cli(["--version"], capsys)
    assert code == 0 and out.strip() == f"jaxspark {__version__}"
    code, out, _ = run_cli(["--help"], capsys)
    assert code == 0
    for verb in ("scenes", "run", "summary", "plot", "calibrate"):
        assert verb in out
    code, out, _ = run_cli(["run", "--help"], capsys)
    assert code == 0
    for flag in ("--n", "--seed", "--t-end", "--set", "--out", "--resume", "--checkpoint-every"):
        assert flag in out
    code, _, err = run_cli([], capsys)
    assert code == 2 and "usage" in err


def test_console_script_subprocess():
    """The installed `jaxspark` script passes main()'s exit code and one-line error through."""
    exe = os.path.join(os.path.dirname(sys.executable), "jaxspark")
    cmd = [exe] if os.path.exists(exe) else [sys.executable, "-m", "jaxspark.cli"]
    p = subprocess.run(cmd + ["run", "--n", "zero", "x"], capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 2
    assert p.stderr.strip().count("\n") == 0 and "Traceback" not in p.stderr
    assert "argument --n: expected an integer >= 1, got 'zero'" in p.stderr


def test_scenes_lists_registry(fakes, capsys):
    code, out, _ = run_cli(["scenes"], capsys)
    assert code == 0
    assert out.splitlines()[0].startswith("walk ")
    assert "A random walk for the CLI tests." in out


def test_scenes_with_an_empty_registry(monkeypatch, capsys):
    empty = _fake_scenes_module()
    empty.names = lambda: []
    monkeypatch.setitem(sys.modules, "jaxspark.scenes", empty)
    code, _, err = run_cli(["scenes"], capsys)
    assert_usage_error(code, err, "no scenes are registered yet")


# =============================================================================================
# bad input: exit 2, one line naming what is wrong, no traceback
# =============================================================================================

BAD_FLAGS = [
    (["run", "walk", "--n", "0"], "argument --n: expected an integer >= 1, got 0"),
    (["run", "walk", "--n", "4.5"], "argument --n: expected an integer >= 1, got '4.5'"),
    (["run", "walk", "--seed", "-1"], "argument --seed: expected an integer >= 0, got -1"),
    (["run", "walk", "--t-end=-1e-7"], "argument --t-end: expected a time > 0 in seconds"),
    (["run", "walk", "--t-end", "-1e-9"], "argument --t-end: expected a time > 0 in seconds, got '-1e-9'"),
    (["run", "walk", "--n-steps", "-3"], "argument --n-steps: expected an integer >= 1, got -3"),
    (["run", "walk", "--t-end", "soon"], "argument --t-end: expected a time > 0 in seconds, got 'soon'"),
    (["run", "walk", "--t-end", "nan"], "argument --t-end: expected a time > 0 in seconds, got 'nan'"),
    (["run", "walk", "--checkpoint-every", "-2"], "argument --checkpoint-every: expected an integer >= 0"),
    (["run", "walk", "--bogus"], "unrecognized arguments: --bogus"),
    (["frobnicate"], "invalid choice: 'frobnicate'"),
    (["plot", "x.h5"], "the following arguments are required: --out"),
]


@pytest.mark.parametrize("argv, fragment", BAD_FLAGS)
def test_bad_flags(fakes, capsys, argv, fragment):
    code, _, err = run_cli(argv, capsys)
    assert_usage_error(code, err, fragment)


def test_bad_run_inputs(fakes, capsys, tmp_path):
    out = str(tmp_path / "o.h5")
    (tmp_path / "afile").write_text("")
    cases = [
        (["run", "wlak", "--out", out], ["unknown value 'wlak'", "did you mean 'walk'?",
                                         "walk, walk-fast"]),
        (["run", "walk", "--set", "sped=2", "--out", out],
         ["unknown key 'sped'", "did you mean 'speed'?"]),
        (["run", "walk", "--set", "speed=fast", "--out", out],
         ["speed: expected a number, got 'fast'"]),
        (["run", "walk", "--set", "n=2.5", "--out", out], ["n: expected an integer, got 2.5"]),
        (["run", "walk", "--set", "speed", "--out", out], ["--set: expected key=value, got 'speed'"]),
        (["run", "walk", "--set", "run.t_ned=1e-9", "--out", out],
         ["unknown run setting", "did you mean 't_end'?"]),
        (["run", "walk", "--set", "run.t_end=-1.0", "--out", out], ["t_end: got -1.0 s, expected > 0 s"]),
        (["run", "walk", "--n", "20000", "--out", out], ["n: got 20000; expected at most 10000"]),
        (["run", "walk", "--out", str(tmp_path / "afile" / "o.h5")],
         ["--out: cannot create directory", "afile"]),
        (["run", "walk", "--out", str(tmp_path)], ["--out:", "is a directory"]),
        (["run", str(tmp_path / "missing.toml"), "--out", out], ["missing.toml", "does not exist"]),
        (["run", "--out", out], ["give a scene name or a .toml scene file"]),
        (["run", "--resume", str(tmp_path / "none.h5")], ["--resume: file", "does not exist"]),
        (["summary", str(tmp_path / "none.h5")], ["summary: file", "does not exist"]),
        (["calibrate", str(tmp_path / "none.toml")], ["calibrate: file", "does not exist"]),
    ]
    for argv, fragments in cases:
        code, _, err = run_cli(argv, capsys)
        assert_usage_error(code, err, *fragments)
        assert not os.path.exists(out), argv  # nothing ran, nothing was written


def test_bad_toml_scene_file(fakes, capsys, tmp_path):
    out = str(tmp_path / "o.h5")
    cases = {
        'scene = "walk"\n[overrides]\nspeeed = 2.0\n': ["unknown key 'speeed'", "did you mean 'speed'?"],
        'scene = "walk"\n[overrides]\nn = "many"\n': ["n: expected an integer, got 'many'"],
        'scene = "wallk"\n': ["unknown value 'wallk'", "did you mean 'walk'?"],
        'scene = "walk"\n[run]\nt_end = 0.0\n': ["t_end: got 0.0 s, expected > 0 s"],
        'scene = "walk"\nt_end = 1e-9\n': ["unknown key 't_end'"],
        'scene = "walk\n': ["invalid TOML"],
    }
    for i, (text, fragments) in enumerate(cases.items()):
        p = tmp_path / f"bad{i}.toml"
        p.write_text(text)
        code, _, err = run_cli(["run", str(p), "--out", out], capsys)
        assert_usage_error(code, err, str(p), *fragments)


def test_summary_of_non_h5md_file(capsys, tmp_path):
    p = tmp_path / "x.h5"
    p.write_text("not hdf5")
    code, _, err = run_cli(["summary", str(p)], capsys)
    assert_usage_error(code, err, "cannot open as HDF5")


def test_calibrate_bad_config_key(capsys, tmp_path):
    p = tmp_path / "c.toml"
    p.write_text("x = 1\n")
    code, _, err = run_cli(["calibrate", str(p)], capsys)
    assert_usage_error(code, err, "unknown key 'x'")


# =============================================================================================
# run -> H5MD -> summary
# =============================================================================================

def test_run_writes_h5md_and_summary(fakes, capsys, tmp_path):
    out = tmp_path / "run.h5"
    code, _, err = run_cli(["run", "walk", "--n", "6", "--seed", "2", "--n-steps", "12",
                            "--set", "speed=0.5", "--out", str(out), "--no-progress"], capsys)
    assert code == 0, err
    assert "done at" in err and "stop: n_steps" in err
    traj = io.read_h5md(out)
    # frame 0 is the initial state, then one frame per 5-step chunk: steps 5, 10, 12
    np.testing.assert_array_equal(traj.step, [0, 5, 10, 12])
    assert traj.n_particles == 6 and traj.geometry == "3d"
    assert traj.species_names == ("e", "ion")
    np.testing.assert_array_equal(traj.observables["mean_speed"].step, np.arange(1, 13))
    assert traj.observables["mean_speed"].unit == "m s-1"
    assert traj.run_info["stop_reason"] == "n_steps"
    assert bool(traj.run_info["completed"]) and traj.run_info["wall_time_s"] > 0
    # the resolved scene: reading it back gives the same run
    import tomllib

    spec = tomllib.loads(traj.scene_toml)
    assert spec["scene"] == "walk"
    assert spec["overrides"] == {"n": 6, "seed": 2, "speed": 0.5}
    assert spec["run"] == {"n_steps": 12, "precision": "float64"}
    assert spec["resolved"]["n"] == 6
    # the checkpoint holds the final state
    ck = io.load_checkpoint(io.checkpoint_path(out))
    assert int(ck.state.step) == 12

    code, stdout, err = run_cli(["summary", str(out)], capsys)
    assert code == 0, err
    lines = stdout.strip().splitlines()
    assert len(lines) == 1
    s = json.loads(lines[0])
    st = traj.state(-1)
    speed = np.linalg.norm(np.asarray(st.velocities), axis=1)
    vmax = speed[np.asarray(st.alive)].max()
    assert s["scene"] == "walk" and s["n_particles"] == 6 and s["n_frames"] == 4
    assert s["final_step"] == 12 and s["stop_reason"] == "n_steps"
    assert s["max_speed_m_s"] == pytest.approx(vmax, rel=1e-15)
    assert s["max_speed_cm_s"] == pytest.approx(100 * vmax, rel=1e-15)
    q = np.asarray(traj.particles["charge"][-1])[np.asarray(st.alive)].sum()
    assert s["total_charge_C"] == pytest.approx(q, rel=1e-12, abs=1e-30)
    assert s["mean_steps_per_particle"] == 12.0
    assert s["observables_final"]["mean_speed"] == pytest.approx(
        float(traj.observables["mean_speed"].value[-1]))


def test_run_refuses_to_overwrite_without_force(fakes, capsys, tmp_path, monkeypatch):
    """An existing output is kept (one line, exit 2) unless --force; --out creates missing
    directories; without --out the default ./run.h5 is announced on stderr."""
    out = tmp_path / "new" / "dir" / "r.h5"
    argv = ["run", "walk", "--n", "3", "--n-steps", "6", "--no-progress", "--out", str(out)]
    code, _, err = run_cli(argv, capsys)
    assert code == 0, err
    assert io.read_h5md(out).step[-1] == 6
    code, _, err = run_cli(argv[:5] + ["1"] + argv[6:], capsys)
    assert code == 2
    assert err.strip().splitlines() == [
        f"jaxspark run: error: --out: {str(out)!r} exists; pass --force to overwrite it "
        f"(or --resume {out} to continue it)"]
    assert io.read_h5md(out).step[-1] == 6  # untouched
    code, _, err = run_cli(argv[:5] + ["1"] + argv[6:] + ["--force"], capsys)
    assert code == 0, err
    assert io.read_h5md(out).step[-1] == 1
    monkeypatch.chdir(tmp_path)
    code, _, err = run_cli(argv[:6] + ["--no-progress"], capsys)
    assert code == 0, err
    assert f"writing {tmp_path / 'run.h5'} (no --out given)" in err
    assert (tmp_path / "run.h5").exists()


def test_calibrate_output_goes_to_out_dir(tmp_path, monkeypatch):
    """Relative [output] paths resolve against out_dir (the CLI's --out-dir, default the current
    directory), not the config's directory; data files still resolve next to the config."""
    from jaxspark import calibrate as cal

    cfg = cal.load_config(EXAMPLE_CALIBRATION, synthesize=False, out_dir=tmp_path / "o")
    assert cfg["history"] == str(tmp_path / "o" / "calibrate_avalanche_history.h5")
    assert cfg["report_path"] in (None, str(tmp_path / "o" / "calibrate_avalanche_report.json"))
    p = cli.build_parser().parse_args(["calibrate", "c.toml"])
    assert p.out_dir == "."


def test_resume_refuses_a_checkpoint_from_another_file(fakes, capsys, tmp_path):
    """A checkpoint copied next to another run's file is detected (the file's run_id is stored
    in the checkpoint): one line, exit 2, the file left as it was."""
    a, b = tmp_path / "a.h5", tmp_path / "b.h5"
    for out, n in ((a, "3"), (b, "4")):
        code, _, err = run_cli(["run", "walk", "--n", n, "--n-steps", "6", "--no-progress",
                                "--out", str(out)], capsys)
        assert code == 0, err
    steps = io.read_h5md(a).step.tolist()
    os.replace(io.checkpoint_path(b), io.checkpoint_path(a))
    code, _, err = run_cli(["run", "--resume", str(a), "--n-steps", "2", "--no-progress"], capsys)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "belongs to another run" in lines[0] and "'b.h5'" in lines[0]
    assert io.read_h5md(a).step.tolist() == steps


def test_run_from_toml_and_t_end(fakes, capsys, tmp_path):
    p = tmp_path / "walk.toml"
    p.write_text('scene = "walk"\n[run]\nt_end = 1.2e-8\nframe_every = 4\n[overrides]\nn = 3\n')
    out = tmp_path / "t.h5"
    code, _, err = run_cli(["run", str(p), "--out", str(out), "--no-progress",
                            "--checkpoint-every", "0"], capsys)
    assert code == 0, err
    traj = io.read_h5md(out)
    assert traj.run_info["stop_reason"] == "t_end"
    assert traj.time[-1] >= 1.2e-8 and traj.time[-2] < 1.2e-8
    assert np.all(np.diff(traj.step)[1:-1] == 4)
    assert traj.n_particles == 3


def test_nan_guard_error_is_one_line(fakes, monkeypatch, capsys, tmp_path):
    """A FloatingPointError from the driver (the NaN guard) ends the run with exit 1, a message,
    the last good frame in the file and no traceback."""

    def failing(scene, params, **kw):
        gen = _iterate(scene, params, **kw)
        yield next(gen)
        yield next(gen)
        raise FloatingPointError("non-finite velocity at step 11, t = 1.1e-8 s, particle 3")

    fakes.iterate = failing
    out = tmp_path / "nan.h5"
    code, _, err = run_cli(["run", "walk", "--out", str(out), "--no-progress"], capsys)
    assert code == 1 and "Traceback" not in err
    assert "non-finite velocity at step 11" in err
    traj = io.read_h5md(out)
    np.testing.assert_array_equal(traj.step, [0, 5, 10])
    assert traj.run_info["stop_reason"].startswith("error: FloatingPointError")
    assert not traj.run_info["completed"]
    assert int(io.load_checkpoint(io.checkpoint_path(out)).state.step) == 10


def test_progress_bar_shows_time_dt_rate(fakes, capsys, tmp_path, monkeypatch):
    import tqdm.auto

    created = []
    real = tqdm.auto.tqdm

    def spy(*a, **kw):
        kw["disable"] = False
        kw["delay"] = 0
        bar = real(*a, **kw)
        created.append(bar)
        return bar

    monkeypatch.setattr(tqdm.auto, "tqdm", spy)
    out = tmp_path / "p.h5"
    code, _, err = run_cli(["run", "walk", "--n-steps", "10", "--t-end", "1e-6", "--out", str(out)],
                           capsys)
    assert code == 0, err
    assert created and created[0].total == 1e-6
    assert "t=" in err and "dt=" in err and "steps/s=" in err and "/1e-06 s" in err


# =============================================================================================
# interrupts, SIGKILL, resume
# =============================================================================================

def _spawn(argv):
    code = ("import sys; sys.path.insert(0, %r); import test_cli; "
            "sys.exit(test_cli.fake_main(sys.argv[1:]))" % TESTS)
    env = {k: v for k, v in os.environ.items() if k != "JAX_ENABLE_X64"}  # the CLI sets it
    return subprocess.Popen([sys.executable, "-c", code] + argv, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)


def _wait_for_frames(path, n_frames, proc, timeout=60.0):
    t0 = time.time()
    while time.time() - t0 < timeout:
        if proc.poll() is not None:
            raise AssertionError(f"exited early: {proc.communicate()}")
        if os.path.exists(path):
            try:
                if io.read_h5md(path).n_frames >= n_frames:
                    return
            except Exception:  # noqa: BLE001 - the file is being written: metadata may be mid-update
                pass
        time.sleep(0.05)
    raise AssertionError("timed out waiting for frames")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_writes_last_frame_and_exits_cleanly(fakes, capsys, tmp_path, sig):
    """SIGTERM / Ctrl-C (SIGINT) part-way: the last frame and a checkpoint are written, the
    run info says why, the exit code is 128 + signal, one message, no traceback. The signal
    is sent to this process by the driver stand-in after its third chunk."""

    def interrupted(scene, params, **kw):
        for i, chunk in enumerate(_iterate(scene, params, **kw)):
            if i == 3:
                os.kill(os.getpid(), sig)
                time.sleep(1.0)  # the handler fires here
            yield chunk

    fakes.iterate = interrupted
    out = str(tmp_path / "sig.h5")
    # the handlers in force before the run: default_int_handler in a terminal, SIG_IGN for
    # SIGINT when pytest was started in the background by a non-interactive shell
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    code, _, err = run_cli(["run", "walk", "--n-steps", "1000", "--out", out, "--no-progress"],
                           capsys)
    after = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    assert code == 128 + sig, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert "interrupted at t = " in err and f"jaxspark run --resume {out}" in err
    traj = io.read_h5md(out)
    np.testing.assert_array_equal(traj.step, [0, 5, 10, 15])  # frames before the signal
    assert traj.run_info["stop_reason"] == f"interrupted ({signal.Signals(sig).name})"
    assert not traj.run_info["completed"]
    ck = io.load_checkpoint(io.checkpoint_path(out))
    assert int(ck.state.step) == 15  # the checkpoint is the last frame
    # the handlers are restored afterwards
    assert after == before


def test_sigkill_then_resume_is_bit_identical(fakes, capsys, tmp_path):
    """A CLI run killed with SIGKILL and resumed ends bit-identical (float64, same seed) to an
    uninterrupted run, and the killed file opens with every frame up to the checkpoint.
    The killed run is a subprocess; the reference and the resumed runs run in-process."""
    args = ["run", "walk", "--n", "5", "--seed", "4", "--n-steps", "60", "--no-progress",
            "--checkpoint-every", "10"]
    ref = str(tmp_path / "ref.h5")
    out = str(tmp_path / "killed.h5")
    proc = _spawn(args + ["--set", "sleep=0.15", "--out", out])
    _wait_for_frames(out, 6, proc)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    killed = io.read_h5md(out)
    ck = io.load_checkpoint(io.checkpoint_path(out))
    ck_step = int(ck.state.step)
    assert 10 <= ck_step < 60
    assert ck_step in set(killed.step.tolist())  # every frame up to the checkpoint is there
    assert killed.n_frames >= 6

    code, _, err = run_cli(args + ["--out", ref], capsys)
    assert code == 0, err
    code, _, err = run_cli(["run", "--resume", out], capsys)
    assert code == 0, err
    a, b = io.read_h5md(ref), io.read_h5md(out)
    assert killed.particles["position"].dtype == np.float64  # the CLI's default precision
    np.testing.assert_array_equal(a.step, b.step)
    for el in a.particles:
        assert a.particles[el].tobytes() == b.particles[el].tobytes(), el  # bit-identical
    assert a.keys.tobytes() == b.keys.tobytes()
    for name in a.observables:
        assert a.observables[name].value.tobytes() == b.observables[name].value.tobytes(), name
        np.testing.assert_array_equal(a.observables[name].step, b.observables[name].step)
    assert b.run_info["stop_reason"] == "n_steps" and bool(b.run_info["completed"])
    # the resumed run kept the killed run's scene (sleep=0.15), not a new one
    import tomllib

    assert tomllib.loads(b.scene_toml)["overrides"]["sleep"] == 0.15


def test_resume_refuses_changes(fakes, capsys, tmp_path):
    out = tmp_path / "r.h5"
    code, _, err = run_cli(["run", "walk", "--n-steps", "5", "--out", str(out), "--no-progress"],
                           capsys)
    assert code == 0, err
    code, _, err = run_cli(["run", "walk-fast", "--resume", str(out)], capsys)
    assert_usage_error(code, err, "does not match the resumed run's scene 'walk'")
    code, _, err = run_cli(["run", "--resume", str(out), "--n", "3"], capsys)
    assert_usage_error(code, err, "--n, --seed, --set and --precision cannot change a resumed run")
    code, _, err = run_cli(["run", "--resume", str(out), "--out", str(tmp_path / "other.h5")],
                           capsys)
    assert_usage_error(code, err, "--out: with --resume the output is the resumed file")
    code, _, err = run_cli(["run", "--resume", str(out)], capsys)
    assert code == 0 and "is already complete" in err
    os.unlink(io.checkpoint_path(out))
    code, _, err = run_cli(["run", "--resume", str(out)], capsys)
    assert_usage_error(code, err, "no checkpoint")


def test_float32_precision(fakes, capsys, tmp_path):
    out = tmp_path / "f32.h5"
    try:
        code, _, err = run_cli(["run", "walk", "--n-steps", "5", "--precision", "float32",
                                "--out", str(out), "--no-progress"], capsys)
        assert code == 0, err
    finally:
        jax.config.update("jax_enable_x64", True)  # the tests' setting (conftest)
    traj = io.read_h5md(out)
    assert traj.particles["position"].dtype == np.float32
    import tomllib

    assert tomllib.loads(traj.scene_toml)["run"]["precision"] == "float32"
    code, _, err = run_cli(["run", "walk", "--precision", "float16"], capsys)
    assert_usage_error(code, err, "argument --precision: invalid choice: 'float16'")


def test_unknown_scene_with_the_real_registry(capsys, tmp_path):
    """The registry jaxspark.scenes ships: a misspelt name gets the nearest and the list."""
    names = cli.scene_names()
    assert names, "jaxspark.scenes registers no scene"
    typo = names[0][:-1] + "x" + names[0][-1]
    code, _, err = run_cli(["run", typo, "--out", str(tmp_path / "o.h5")], capsys)
    assert_usage_error(code, err, f"unknown value {typo!r}", f"did you mean {names[0]!r}?",
                       ", ".join(names))
    code, out, _ = run_cli(["scenes"], capsys)
    assert code == 0 and [ln.split()[0] for ln in out.splitlines()] == names


# =============================================================================================
# plot
# =============================================================================================

def test_plot_calls_plot_module(monkeypatch, capsys, tmp_path):
    states = [make_state(np.random.default_rng(0).random((3, 2)), np.ones(3), geometry="axisym")]
    path = tmp_path / "a.h5"
    with io.H5MDWriter(path, n_particles=3, geometry="axisym") as w:
        w.append(states[0])
    seen = {}

    def plot_run(traj, out_dir):
        seen["n"] = traj.n_frames
        p = os.path.join(out_dir, "fig.png")
        open(p, "wb").close()
        return [p]

    mod = types.ModuleType("jaxspark.plot")
    mod.plot_run = plot_run
    monkeypatch.setitem(sys.modules, "jaxspark.plot", mod)
    out_dir = tmp_path / "figs" / "sub"
    code, out, err = run_cli(["plot", str(path), "--out", str(out_dir)], capsys)
    assert code == 0, err
    assert seen == {"n": 1} and out.strip() == str(out_dir / "fig.png")

    (tmp_path / "file").write_text("")
    code, _, err = run_cli(["plot", str(path), "--out", str(tmp_path / "file")], capsys)
    assert_usage_error(code, err, "exists and is not a directory")


def test_summary_reads_the_run_stored_frame_summary_without_jax(fakes, capsys, tmp_path,
                                                                monkeypatch):
    """A completed run stores diagnostics.summary of its last frame; `jaxspark summary` prints
    the same values as recomputing them from the stored frames, and (in a fresh process) does
    so without importing JAX. A stale stored summary (another frame) is recomputed, with a note."""
    from jaxspark import diagnostics, readback

    monkeypatch.setattr(cli, "store_frame_summary", STORE_FRAME_SUMMARY)
    out = tmp_path / "run.h5"
    code, _, err = run_cli(["run", "walk", "--n", "6", "--seed", "3", "--n-steps", "12",
                            "--out", str(out), "--no-progress"], capsys)
    assert code == 0, err
    traj = io.read_h5md(out)
    assert traj.run_info[readback.SUMMARY_STEP_KEY] == 12
    recomputed = cli._json_safe({**cli.file_summary(traj), **diagnostics.summary(traj)})
    assert {"particle_power_W", "centre_power_density_W_cm3",
            "max_charge_density_C_m3"} <= set(recomputed)
    code, stdout, err = run_cli(["summary", str(out)], capsys)
    assert code == 0 and err == "", err
    assert json.loads(stdout) == json.loads(json.dumps(recomputed))

    probe = ("import json, sys; from jaxspark.cli import main; code = main(['summary', sys.argv[1]]); "
             "print(json.dumps(sorted(m for m in sys.modules if m == 'jax' or m.startswith('jax.'))))")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([os.path.dirname(TESTS),
                                                        os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.run([sys.executable, "-c", probe, str(out)], capture_output=True,
                          text=True, env=env, timeout=120)
    assert proc.returncode == 0, proc.stderr
    first, last = proc.stdout.strip().splitlines()
    assert json.loads(last) == [] and json.loads(first) == json.loads(stdout)

    # a summary stored for another frame (a resume cut short) is not used
    stale = dataclasses.replace(traj, run_info={**traj.run_info, readback.SUMMARY_STEP_KEY: 5})
    assert readback.stored_summary(stale) is None and readback.stored_summary(traj) is not None


def test_summary_power_and_ledgers(capsys, tmp_path):
    """Power, energy ledger and charge ledger from the run driver's observables (synthetic
    numbers; the charge ledger closes to 1e-12 relative when built to close)."""
    from jaxspark.units import ELEMENTARY_CHARGE as e

    st0 = make_state(np.zeros((3, 3)), [1e6, 2e6, 3e6], species=[0, 1, 1])
    path = tmp_path / "l.h5"
    q0 = np.array([-1e6 * e, 5e6 * e])  # species e (z = -1) and ion (z = +1)
    chem = np.array([[10.0, 10.0], [400.0, 300.0]])  # cumulative counts created
    outflow = np.array([[0.0, 0.0], [0.0, 2e6 * e]])  # cumulative charge that left
    charge = q0 + e * np.array([-1.0, 1.0]) * chem - outflow
    with io.H5MDWriter(path, n_particles=3, geometry="3d", species_names=["e", "ion"],
                       charge_numbers=[-1, 1]) as w:
        w.append(st0)
        w.append_observable_series({
            "power": [1.0, 2.0], "collisional_loss": [0.5, 1.9],
            "ledger_residual": [0.0, 1e-9], "ledger_scale": [1.0, 2.0],
            "charge": charge, "outflow_charge": outflow, "chemistry_counts": chem},
            step=[10, 20], time=[1e-9, 2e-9])
    code, out, err = run_cli(["summary", str(path)], capsys)
    assert code == 0, err
    s = json.loads(out)
    assert s["total_power_W"] == 2.0 and s["total_power_erg_s"] == 2.0e7
    assert s["collisional_loss_W"] == 1.9
    assert s["power_balance_rel"] == pytest.approx(0.05, rel=1e-12)
    assert s["energy_ledger"] == {"residual_J": 1e-9, "scale_J": 2.0, "relative_residual": 5e-10}
    cl = s["charge_ledger"]
    assert cl["initial_C"] == pytest.approx(q0.sum(), rel=1e-14)
    assert cl["outflow_C"] == pytest.approx(2e6 * e, rel=1e-14)
    assert cl["relative_residual"] < 1e-12
    assert s["observable_units"]["power"] == "W"
    code, table, err = run_cli(["summary", str(path), "--pretty"], capsys)
    assert code == 0, err
    rows = dict(line.split(None, 1) for line in table.splitlines() if not line.endswith(":"))
    assert rows["total_power_W"] == "2" and rows["energy_ledger.relative_residual"] == "5e-10"
    assert rows["power"] == "2 W"
    # every key the summary prints is documented in docs/summary.md
    doc = open(os.path.join(TESTS, "..", "docs", "summary.md"), encoding="utf-8").read()

    def keys(d, prefix=""):
        for k, v in d.items():
            if k in ("observables_final", "observable_units"):
                yield prefix + k
            elif isinstance(v, dict):
                yield from keys(v, prefix + k + ".")
            else:
                yield prefix + k
    missing = [k for k in keys(s) if f"`{k.split('.')[-1]}`" not in doc]
    assert not missing, missing


def test_summary_merges_diagnostics(monkeypatch, capsys, tmp_path):
    st = make_state(np.zeros((2, 3)), np.ones(2), velocities=[[3.0, 4.0, 0.0], [0.0, 0.0, 1.0]])
    path = tmp_path / "d.h5"
    with io.H5MDWriter(path, n_particles=2, geometry="3d") as w:
        w.append(st)
    mod = types.ModuleType("jaxspark.diagnostics")
    mod.summary = lambda traj: {"total_power_W": np.float64(2.5), "nan_value": float("nan")}
    monkeypatch.setitem(sys.modules, "jaxspark.diagnostics", mod)
    code, out, err = run_cli(["summary", str(path)], capsys)
    assert code == 0 and "no stored summary" in err and len(err.splitlines()) == 1, err
    s = json.loads(out)
    assert s["total_power_W"] == 2.5 and s["nan_value"] is None
    assert s["max_speed_m_s"] == 5.0 and s["max_speed_cm_s"] == 500.0


def test_signal_while_frame_0_is_written_leaves_a_resumable_file(fakes, capsys, tmp_path, monkeypatch):
    """Ctrl-C after the initial state exists but before frame 0 is on disk (the signal arrives
    inside the first H5MD append): the frame and its checkpoint are still written, then the
    run ends with exit 130 and one line, and --resume continues the file."""
    real_append = io.H5MDWriter.append
    sent = []

    def append(self, state, **kw):
        if not sent:
            sent.append(True)
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.5)  # the handler fires here
        return real_append(self, state, **kw)

    monkeypatch.setattr(io.H5MDWriter, "append", append)
    out = str(tmp_path / "w.h5")
    code, _, err = run_cli(["run", "walk", "--n-steps", "20", "--out", out, "--no-progress"], capsys)
    assert code == 130, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert "interrupted at t = 0 s, step 0" in err, err
    traj = io.read_h5md(out)
    np.testing.assert_array_equal(traj.step, [0])
    assert traj.run_info["stop_reason"] == "interrupted (SIGINT)"
    assert int(io.load_checkpoint(io.checkpoint_path(out)).state.step) == 0
    monkeypatch.setattr(io.H5MDWriter, "append", real_append)
    code, _, err = run_cli(["run", "--resume", out, "--no-progress"], capsys)
    assert code == 0, err
    assert io.read_h5md(out).step[-1] == 20


def _start_run(args):
    """A real `jaxspark run` subprocess with SIGINT at its default (a background pytest may
    have inherited SIG_IGN), stderr piped line by line."""
    env = dict(os.environ, PYTHONPATH=os.path.dirname(TESTS),
               XLA_FLAGS="--xla_cpu_multi_thread_eigen=false")
    return subprocess.Popen([sys.executable, "-c", "import sys; from jaxspark.cli import main; "
                             "sys.exit(main())", "run", *args],
                            stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, env=env,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


def _wait_for(p, fragment, timeout=60.0):
    t0, seen = time.monotonic(), []
    while time.monotonic() - t0 < timeout:
        line = p.stderr.readline()
        if not line:
            break
        seen.append(line)
        if fragment in line:
            return seen
    p.kill()
    raise AssertionError(f"no {fragment!r} in {seen}")


def test_ctrl_c_during_compilation_and_start_up_is_one_line_and_resumable(tmp_path):
    """A real SIGINT to a real run: while the step compiles (after the phase line says so) the
    run ends with exit 130, no traceback, one closing line, and a file --resume continues;
    during start-up (scene being built) it ends with exit 130 and one line too. The phases
    are printed as they happen (stderr is a pipe, not a terminal)."""
    out = str(tmp_path / "c.h5")
    p = _start_run(["dielectric-relaxation", "--n-steps", "100000", "--out", out])
    seen = _wait_for(p, "compiling the step")
    assert any("building the initial state" in s for s in seen)
    time.sleep(0.3)
    p.send_signal(signal.SIGINT)
    rest = p.stderr.read()
    assert p.wait(timeout=60) == 130, rest
    assert "Traceback" not in rest
    assert rest.strip().splitlines()[-1].startswith("jaxspark: interrupted at t = ")
    res = io.resume(out)
    res.writer.close()
    assert int(res.checkpoint.state.step) >= 0

    p = _start_run(["dielectric-relaxation", "--n-steps", "100000", "--out",
                    str(tmp_path / "d.h5")])
    _wait_for(p, "building scene")
    p.send_signal(signal.SIGINT)
    rest = p.stderr.read()
    assert p.wait(timeout=60) == 130, rest
    assert "Traceback" not in rest
    assert len([s for s in rest.strip().splitlines() if "interrupted" in s]) == 1, rest
