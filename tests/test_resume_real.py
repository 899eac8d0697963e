"""SIGKILL part-way through a real `jaxspark run` (the registered gaussian-drift scene, float64),
then `--resume`: the final state is bit-identical to an uninterrupted run, and the file the kill
left opens and holds every frame up to the last checkpoint (issue: robustness)."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from jaxspark import io

ARGS = ["run", "gaussian-drift", "--set", "n_per_axis=7", "--n-steps", "400", "--frame-every", "2",
        "--no-progress"]


def _cli(args, **kw):
    cmd = [sys.executable, "-c", "import sys; from jaxspark.cli import main; sys.exit(main())", *args]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


@pytest.mark.slow
def test_sigkill_real_run_then_resume_is_bit_identical(tmp_path):
    ref_out, out = tmp_path / "ref.h5", tmp_path / "killed.h5"
    ref = _cli(ARGS + ["--out", str(ref_out)])
    victim = _cli(ARGS + ["--out", str(out)])
    ckpt = io.checkpoint_path(str(out))
    t0 = time.time()
    while time.time() - t0 < 600:
        if os.path.exists(ckpt):
            try:
                if int(io.load_checkpoint(ckpt).state.step) >= 10:
                    break
            except Exception:  # noqa: BLE001 - being written: try again
                pass
        if victim.poll() is not None:
            break
        time.sleep(0.05)
    finished_early = victim.poll() is not None
    victim.send_signal(signal.SIGKILL)
    victim.wait()
    assert ref.wait(timeout=600) == 0, ref.stderr.read()
    # 400 steps with a checkpoint (fsync) every 2 leave ample time to kill after step 10; a run
    # that finished anyway would not test the resume, so that is a failure, not a skip
    assert not finished_early, "the run finished before it could be killed"
    killed = io.read_h5md(str(out))  # the file left by SIGKILL opens
    last_ckpt = int(io.load_checkpoint(ckpt).state.step)
    assert int(killed.step[-1]) >= last_ckpt
    np.testing.assert_array_equal(killed.step[: last_ckpt // 2 + 1], np.arange(0, last_ckpt + 1, 2))
    res = _cli(["run", "--resume", str(out), "--no-progress"])
    assert res.wait(timeout=600) == 0, res.stderr.read()
    a, b = io.read_h5md(str(ref_out)), io.read_h5md(str(out))
    assert int(a.step[-1]) == int(b.step[-1]) == 400
    for name in ("position", "velocity", "charge"):
        np.testing.assert_array_equal(a.particles[name][-1], b.particles[name][-1])
