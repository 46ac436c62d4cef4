"""``rrto-slam sweep``: suites, the table, worker deaths, resume and Ctrl-C, on a local Ray instance with 2 CPUs
and tiny synthetic sequences from the project's generator."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from rrto_slam.cli import main
from rrto_slam.errors import InputError
from rrto_slam.run_folder import RunFolder
from rrto_slam.sweep import STOP_MARKER, RunSpec, Sequence, Suite, aggregate, load_suite, sweep

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "NUMBA_NUM_THREADS": "1", "RAY_USAGE_STATS_ENABLED": "0"}


@pytest.fixture(scope="module")
def seqs(tmp_path_factory) -> Path:
    from rrto_slam.synthetic import write_sequence

    root = tmp_path_factory.mktemp("sweep_data")
    write_sequence(root / "a", frames=7, width=64, height=48, seed=5, motion="smooth", video=False)
    write_sequence(root / "b", frames=5, width=64, height=48, seed=6, motion="smooth", video=False)
    # long enough that the second of two runs is still tracking when a stop sent as it starts arrives (the stop
    # marker is polled every half second; seven frames of `a` can be tracked within that on a fast machine)
    write_sequence(root / "long", frames=30, width=64, height=48, seed=5, motion="smooth", video=False)
    return root


def _suite(folder: Path, text: str) -> Path:
    path = folder / "suite.yaml"
    path.write_text(text)
    return path


def _status(run_dir: Path) -> str | None:
    meta = RunFolder(run_dir).read_meta()
    return meta["status"] if meta else None


def _wait(what, timeout: float = 240.0, proc: subprocess.Popen | None = None) -> None:
    t0 = time.monotonic()
    while not what():
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"the sweep ended (rc {proc.returncode}) first: {proc.stderr.read()[-2000:]}")
        assert time.monotonic() - t0 < timeout, "timed out"
        time.sleep(0.1)


# -- the suite file (no Ray) -----------------------------------------------------------------------------------------

def test_suite_paths_options_and_runs(tmp_path):
    (tmp_path / "calib.txt").write_text("500 500 320 240\n")
    path = _suite(tmp_path, """
sequences:
  - path: data/seq_a
  - {path: videos/b.mp4, name: bee, intrinsics-file: calib.txt, set: [tracking.lambda_depth=0], gt: gt.txt}
variants: [photometric, rrto-graph]
config: fast
seeds: [0, 1]
""")
    suite = load_suite(path)
    a, b = suite.sequences
    assert (a.name, a.path) == ("seq_a", str(tmp_path / "data" / "seq_a"))
    assert b.name == "bee" and b.gt == str(tmp_path / "gt.txt")
    assert b.options == {"intrinsics_file": str(tmp_path / "calib.txt"), "set": ["tracking.lambda_depth=0"]}
    runs = suite.runs()
    assert [r.key for r in runs][:4] == ["seq_a/photometric-0", "seq_a/photometric-1", "seq_a/rrto-graph-0",
                                         "seq_a/rrto-graph-1"]
    assert len(runs) == 8
    call = runs[-1].track_call()
    assert (runs[-1].sequence.path, runs[-1].variant) == (b.path, "rrto-graph")
    assert call == {"config": "fast", "overrides": ["tracking.lambda_depth=0"], "settings": {"seed": 1},
                    "input": {"intrinsics_file": str(tmp_path / "calib.txt")}}
    # --sequence replaces the file's list; its paths are the user's, relative to the working directory
    suite = load_suite(path, ["x/c"])
    assert [s.path for s in suite.sequences] == [str(Path.cwd() / "x" / "c")]
    assert len(suite.runs()) == 4


@pytest.mark.parametrize("text, message", [
    ("variants: [photometric]", "lists no sequences"),
    ("sequences: [a]\nvariants: [nope]", "unknown variant 'nope'"),
    ("sequences: [a]\nvariants: []", "lists no variants"),
    ("sequences: [a]\nvariants: [photometric]\nspeed: 3", "unknown key 'speed'"),
    ("sequences: [{path: a, strid: 5}]\nvariants: [photometric]", "'strid' is not a track option"),
    ("sequences: [{path: a, out: x}]\nvariants: [photometric]", "set by the sweep itself"),
    ("sequences: [x/a, y/a]\nvariants: [photometric]", "two sequences are named 'a'"),
    ("sequences: [a]\nvariants: [photometric]\nseeds: [1, 1]", "seeds must be"),
    ("sequences: [{stride: 2}]\nvariants: [photometric]", "needs a path"),
    ("[1, 2", "not valid YAML"),
    ("sequences: [a]\nvariants: [photometric]\nconfig: nopreset", "nopreset: no such config file or preset"),
    ("sequences: [{path: a, config: missing.yaml}]\nvariants: [photometric]", "missing.yaml: no such config file"),
    ("- a\n- b", "a suite file must be a mapping"),
])
def test_bad_suites_are_one_line_errors(tmp_path, text, message):
    with pytest.raises(InputError, match=message):
        load_suite(_suite(tmp_path, text))


def test_the_shipped_ablation_suite(tmp_path):
    from rrto_slam.variants import VARIANTS

    path = REPO / "configs" / "suites" / "ablation.yaml"
    with pytest.raises(InputError, match="lists no sequences"):
        load_suite(path)
    suite = load_suite(path, [str(tmp_path / "s1"), str(tmp_path / "s2")])
    assert suite.variants == ["photometric", "mp-ungated", "mp-gated", "wj-photo", "wj-uniform", "wj-fb",
                              "full-uniform", "rrto", "rrto-graph"]
    assert all(v in VARIANTS for v in suite.variants)
    assert len(suite.runs()) == 18 and suite.runs()[0].key == "s1/photometric-0"


def test_aggregate_means_and_missing_cells():
    s1, s2 = Sequence("s1", "/s1"), Sequence("s2", "/s2")
    suite = Suite([s1, s2], ["v"], seeds=[0, 1])

    def rec(seq, seed, ate, status="complete"):
        r = {"key": RunSpec(seq, "v", seed).key, **RunSpec(seq, "v", seed).request(), "status": status,
             "seconds_per_frame": 1.0}
        if status == "complete":
            r["metrics"] = {"ate_rmse": ate, "rpe_trans_rmse": 2 * ate, "rpe_rot_rmse_deg": 1.0}
        else:
            r["reason"] = "boom"
        return r

    table = aggregate(suite, [rec(s1, 0, 1.0), rec(s1, 1, 3.0), rec(s2, 0, 5.0), rec(s2, 1, 0, "failed")])
    row = table["rows"][0]
    assert row["sequences"]["s1"]["ate_rmse"] == 2.0  # the mean over the seeds
    assert row["sequences"]["s2"]["ate_rmse"] == 5.0 and row["sequences"]["s2"]["failed"] == ["boom"]
    assert row["mean"]["ate_rmse"] == 3.5 and row["mean"]["psnr"] is None
    table = aggregate(suite, [rec(s1, 0, 1.0), rec(s2, 0, 0, "failed"), rec(s2, 1, 0, "failed")])
    assert table["rows"][0]["sequences"]["s2"]["ate_rmse"] is None
    assert table["rows"][0]["mean"]["ate_rmse"] is None  # no mean over a subset of the sequences


def test_an_earlier_sweep_is_continued_only_with_resume(tmp_path):
    suite = Suite([Sequence("s", str(tmp_path))], ["photometric"])
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    with pytest.raises(InputError, match="not a sweep's"):
        sweep(suite, out)
    (out / "notes.txt").unlink()
    (out / "sweep.json").write_text("{}")
    with pytest.raises(InputError, match="pass --resume"):
        sweep(suite, out)
    with pytest.raises(InputError, match="at least 1"):
        sweep(suite, tmp_path / "new", cpus_per_run=0)


def test_an_unreachable_cluster_is_one_line_and_leaves_no_folder(tmp_path):
    suite = Suite([Sequence("s", str(tmp_path))], ["photometric"])
    with pytest.raises(InputError, match="no Ray head answers"):
        sweep(suite, tmp_path / "new", address="127.0.0.1:1")  # Ray itself would retry for minutes
    with pytest.raises(InputError, match="give auto or HOST:PORT"):
        sweep(suite, tmp_path / "new", address="head-without-port")
    assert not (tmp_path / "new").exists()


# -- one local Ray instance for the tests below ------------------------------------------------------------------------

@pytest.fixture(scope="module")
def local_ray():
    import ray

    os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def two_by_two(seqs, local_ray, tmp_path_factory):
    """2 sequences (and one that cannot be tracked) x 2 variants, one CPU per run."""
    folder = tmp_path_factory.mktemp("sweep_2x2")
    (folder / "broken").mkdir()
    (folder / "broken" / "rgb.txt").write_text("# timestamp filename\n")  # a TUM folder that lists no image
    suite = load_suite(_suite(folder, f"sequences: [{seqs / 'a'}, {seqs / 'b'}, {folder / 'broken'}]\n"
                                      "variants: [photometric, mp-ungated]\nconfig: fast\n"))
    out = folder / "out"
    table = sweep(suite, out, cpus_per_run=1, progress=False)
    return out, table


@pytest.mark.slow
def test_the_table_is_eval_of_each_run_folder(two_by_two):
    from rrto_slam.report import evaluate

    out, table = two_by_two
    assert table == json.loads((out / "table.json").read_text())
    assert (out / "ablation.png").stat().st_size > 0
    rows = {r["variant"]: r for r in table["rows"]}
    for seq in ("a", "b"):
        for variant in ("photometric", "mp-ungated"):
            metrics = evaluate(out / seq / variant)
            cell = rows[variant]["sequences"][seq]
            for key in ("ate_rmse", "rpe_trans_rmse", "rpe_rot_rmse_deg", "paper_ate", "paper_rpe_t", "paper_rpe_r"):
                assert cell[key] == metrics[key], (seq, variant, key)
            assert RunFolder(out / seq / variant).meta()["status"] == "complete"
    md = (out / "table.md").read_text()
    assert f"{rows['photometric']['sequences']['a']['ate_rmse']:.4f}" in md
    # the sequence that cannot be tracked: one failed row per variant with its reason, and the others complete
    failed = [r for r in table["runs"] if r["status"] == "failed"]
    assert sorted(r["key"] for r in failed) == ["broken/mp-ungated", "broken/photometric"]
    assert all("lists no images" in r["reason"] for r in failed)
    assert sum(r["status"] == "complete" for r in table["runs"]) == 4
    assert "lists no images" in md and rows["photometric"]["mean"]["ate_rmse"] is None


@pytest.mark.slow
def test_a_run_in_a_sweep_equals_the_same_run_alone(two_by_two, seqs, local_ray, tmp_path):
    out, _ = two_by_two
    alone = tmp_path / "alone"
    assert main(["track", str(seqs / "b"), "--out", str(alone), "--config", "fast", "--variant", "mp-ungated",
                 "--no-progress"]) == 0
    assert (alone / "trajectory.txt").read_text() == (out / "b" / "mp-ungated" / "trajectory.txt").read_text()
    # and the same run from another process that joins the running Ray instance as it would join a cluster
    suite = _suite(tmp_path, f"sequences: [{seqs / 'b'}]\nvariants: [mp-ungated]\nconfig: fast\n")
    address = local_ray.get_runtime_context().gcs_address
    res = subprocess.run([sys.executable, "-m", "rrto_slam.cli", "sweep", str(suite), "--out", str(tmp_path / "joined"),
                          "--address", address, "--no-progress"], env=ENV, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    joined = tmp_path / "joined" / "b" / "mp-ungated" / "trajectory.txt"
    assert joined.read_text() == (alone / "trajectory.txt").read_text()


@pytest.mark.slow
def test_a_killed_worker_is_retried_from_the_checkpoint(two_by_two, seqs, local_ray, tmp_path):
    baseline, _ = two_by_two
    suite = load_suite(_suite(tmp_path, f"sequences: [{{path: {seqs / 'a'}, checkpoint-every: 2}}]\n"
                                        "variants: [photometric]\nconfig: fast\n"))
    out = tmp_path / "out"
    run_dir = out / "a" / "photometric"
    result = {}
    thread = threading.Thread(target=lambda: result.update(sweep(suite, out, cpus_per_run=1, progress=False)))
    thread.start()
    try:
        _wait(lambda: (run_dir / "checkpoint.pt").is_file())
        pid = int((run_dir / ".lock").read_text())  # the process tracking the run holds its folder's lock
        assert pid != os.getpid()
        os.kill(pid, signal.SIGKILL)
    finally:
        thread.join(timeout=300)
    assert not thread.is_alive()
    (record,) = result["runs"]
    assert record["status"] == "complete" and record["action"] == "resumed", record
    assert record["pid"] != pid and record["resumed_at_position"] >= 2
    assert (run_dir / "trajectory.txt").read_text() == (baseline / "a" / "photometric" / "trajectory.txt").read_text()


@pytest.mark.slow
def test_resume_reuses_a_run_only_for_the_same_request(seqs, local_ray, tmp_path):
    out = tmp_path / "out"

    def run(path: Path, resume: bool) -> dict:
        suite = load_suite(_suite(tmp_path, f"sequences: [{{path: {path}, name: s, max-frames: 4}}]\n"
                                            "variants: [photometric]\nconfig: fast\n"))
        (record,) = sweep(suite, out, cpus_per_run=2, resume=resume, progress=False)["runs"]
        return record

    assert run(seqs / "b", False)["action"] == "tracked"
    assert run(seqs / "b", True)["action"] == "reused"
    # the same name and settings on another input: the run folder holds the other input's run, tracked anew
    record = run(seqs / "a", True)
    assert record["action"] == "tracked" and record["status"] == "complete"
    assert RunFolder(out / "s" / "photometric").meta()["source"]["path"] == str((seqs / "a").resolve())


# -- Ctrl-C, then --resume (the command line, joining the running Ray instance) ----------------------------------------

@pytest.mark.slow
def test_ctrl_c_keeps_what_finished_and_resume_reruns_only_the_rest(seqs, local_ray, tmp_path):
    suite = _suite(tmp_path, f"sequences: [{{path: {seqs / 'long'}, checkpoint-every: 2, "
                             "set: [local.max_iters=3, mapping.replay_iters=1]}]\n"
                             "variants: [photometric, mp-ungated]\nconfig: fast\n")
    out = tmp_path / "out"
    # Ctrl-C as at a terminal: a process started in the background of a non-interactive shell (as a test run may
    # be) inherits SIGINT ignored, and Python then raises no KeyboardInterrupt for it
    cmd = [sys.executable, "-c", "import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
           "from rrto_slam.cli import main; sys.exit(main(sys.argv[1:]))",
           "sweep", str(suite), "--out", str(out), "--cpus-per-run", "2",
           "--no-progress", "--address", local_ray.get_runtime_context().gcs_address]
    proc = subprocess.Popen(cmd, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        # runs go one at a time (2 CPUs each): interrupt once the first is complete and the second is tracking
        _wait(lambda: sorted(map(str, (_status(out / "long" / "photometric"), _status(out / "long" / "mp-ungated"))))
              == ["complete", "running"], proc=proc)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 130, err[-2000:]
    runs = json.loads((out / "sweep.json").read_text())["runs"]
    status = {k: r["status"] for k, r in runs.items()}
    assert sorted(status.values()) == ["complete", "interrupted"], status
    done = next(k for k, s in status.items() if s == "complete")
    rest = next(k for k, s in status.items() if s != "complete")
    assert "interrupted" in (out / "table.md").read_text()
    # the run that was going stopped as `track` stops on Ctrl-C
    assert _status(out / rest) == "interrupted"
    kept = (out / done / "trajectory.txt").stat().st_mtime_ns

    res = subprocess.run(cmd + ["--resume"], env=ENV, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    runs = json.loads((out / "sweep.json").read_text())["runs"]
    assert runs[done]["status"] == runs[rest]["status"] == "complete"
    assert runs[done]["action"] == "reused" and runs[rest]["action"] in ("tracked", "resumed")
    assert (out / done / "trajectory.txt").stat().st_mtime_ns == kept  # not tracked again
    assert "2 of 2 runs complete" in res.stdout
    assert not (out / STOP_MARKER).exists()
