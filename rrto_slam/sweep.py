"""``rrto-slam sweep``: every (sequence, variant, seed) of a suite as one ``track`` run on Ray, and one table.

A suite is a YAML file::

    sequences:            # each: path, plus any track option by its long name; optional name, gt
      - path: data/seq_a
      - {path: videos/b.mp4, intrinsics: "500,500,320,240", gt: videos/b_groundtruth.txt}
    variants: [photometric, rrto-graph]
    config: fast          # optional: a preset name or a YAML file, as `track --config`
    seeds: [0]            # optional

Relative paths in it (``path``, ``gt``, ``intrinsics_file``, a ``config`` file) are relative to the suite file.
Each run is one Ray task that declares ``num_cpus`` and sets the compiled kernels' threads to it, and writes the
run folder ``DIR/<sequence>/<variant>[-<seed>]/`` exactly as ``track`` does (the seed suffix when the suite lists
seeds). ``DIR/sweep.json`` keeps every run's request and outcome; ``DIR/table.md``, ``table.json`` and
``ablation.png`` are the results, written when the sweep ends (also after Ctrl-C, with what finished).

What happens to a run folder that is already there (:func:`execute`): a complete run whose ``config_hash`` is the
one asked for and whose request (sequence options, variant, seed) is unchanged is reused as it is; an unfinished
one (a worker that died, an interrupted sweep) continues from its checkpoint; anything else is tracked anew. So a
task Ray retries after its worker died resumes where the run's last checkpoint left it, and ``--resume`` reruns
only what did not finish. A run that fails for its own reasons (bad input, divergence) is one failed row with its
one-line reason; the other runs go on.

Inputs and DIR must be on a file system every worker sees: a worker that cannot see them says so in the run's
row instead of waiting.
"""

from __future__ import annotations

import _thread
import contextlib
import json
import logging
import math
import os
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from rrto_slam.api import INPUT_OPTIONS, SETTING_OPTIONS, TRACK_OPTIONS, make_config, open_for
from rrto_slam.config import preset_path, read_yaml_mapping
from rrto_slam.errors import InputError, RrtoError
from rrto_slam.file_interface import save_figure, write_text_atomic
from rrto_slam.run_folder import CHECKPOINT, RunFolder
from rrto_slam.variants import VARIANTS, variant_path

SWEEP_JSON = "sweep.json"
TABLE_MD = "table.md"
TABLE_JSON = "table.json"
ABLATION_PNG = "ablation.png"
# written by the driver on Ctrl-C: each task stops at its next frame (its run keeps its checkpoint), queued tasks
# return at once. Never ``ray.cancel``: a cancel that races a task's reply crashes Ray's driver (ray#54527)
STOP_MARKER = "sweep.stop"

# options the sweep sets itself, per run
_RESERVED = {"out", "resume", "variant", "seed", "overwrite", "no_progress", "input", "view", "view_host",
             "view_port"}
_PATH_OPTIONS = ("intrinsics_file",)
# (key in eval's metrics, column heading, format); the paper columns follow the CF-3DGS protocol
TRAJECTORY_COLUMNS = [("ate_rmse", "ATE (m)", "{:.4f}"), ("rpe_trans_rmse", "RPE_t (m)", "{:.4f}"),
                      ("rpe_rot_rmse_deg", "RPE_r (deg)", "{:.3f}")]
PAPER_COLUMNS = [("paper_ate", "ATE", "{:.4f}"), ("paper_rpe_t", "RPE_t", "{:.3f}"),
                 ("paper_rpe_r", "RPE_r", "{:.3f}")]
VIEW_COLUMNS = [("psnr", "PSNR", "{:.2f}"), ("ssim", "SSIM", "{:.3f}")]
METRICS = [k for k, _, _ in TRAJECTORY_COLUMNS + PAPER_COLUMNS + VIEW_COLUMNS]


@dataclass(frozen=True)
class Sequence:
    """One input of a suite: ``path``, the track options it is tracked with, and the reference (``gt``) it is
    scored against when the input has none of its own."""

    name: str
    path: str
    options: dict = field(default_factory=dict)
    gt: str | None = None


@dataclass(frozen=True)
class RunSpec:
    """One run of a sweep: a sequence, a variant, a seed (None: the config's), a config preset or file."""

    sequence: Sequence
    variant: str
    seed: int | None = None
    config: str | None = None

    @property
    def key(self) -> str:
        """The run folder below DIR: ``sequence/variant[-seed]``."""
        suffix = f"-{self.seed}" if self.seed is not None else ""
        return f"{self.sequence.name}/{self.variant}{suffix}"

    def request(self) -> dict:
        """What was asked of this run, as sweep.json keeps it (compared on ``--resume``)."""
        return {"sequence": self.sequence.name, "path": self.sequence.path, "options": self.sequence.options,
                "gt": self.sequence.gt, "variant": self.variant, "seed": self.seed, "config": self.config}

    def track_call(self) -> dict:
        """This run as :func:`rrto_slam.api.make_config` and :func:`rrto_slam.api.open_input` take it: ``config``,
        ``overrides``, ``settings`` and ``input`` (the input options), from the sequence's options, the suite's
        config and the run's variant and seed."""
        opts = dict(self.sequence.options)
        config = opts.pop("config", self.config)
        overrides = opts.pop("set", [])
        settings = {k: opts[k] for k in SETTING_OPTIONS if k in opts}
        if self.seed is not None:
            settings["seed"] = self.seed
        inputs = {k: _input_value(k, opts[k]) for k in INPUT_OPTIONS if k in opts}
        return {"config": config, "overrides": [str(o) for o in (overrides if isinstance(overrides, list)
                                                                 else [overrides])],
                "settings": settings, "input": inputs}


def _input_value(key: str, value):
    """A suite's value of an input option as the option takes it (a YAML number for a text option, ...)."""
    if key == "raw_depth":
        return bool(value)
    if key == "rolling_shutter":
        try:
            return float(value)
        except (TypeError, ValueError):
            raise InputError(f"rolling_shutter: a readout time in seconds, got {value!r}") from None
    return str(value)


@dataclass
class Suite:
    sequences: list[Sequence]
    variants: list[str]
    config: str | None = None
    seeds: list[int] | None = None
    path: str | None = None

    def runs(self) -> list[RunSpec]:
        seeds = self.seeds if self.seeds else [None]
        return [RunSpec(seq, v, s, self.config) for seq in self.sequences for v in self.variants for s in seeds]


def _track_options() -> set[str]:
    """The option names (underscored) a sequence of a suite may name: those of one track run, and the ones the
    sweep sets itself (named to be refused as such)."""
    return set(TRACK_OPTIONS) | _RESERVED


def load_suite(path: Path, sequences: list[str] | None = None) -> Suite:
    """Read and check a suite file; ``sequences`` (paths, from ``--sequence``) replace the file's own list."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such suite file")
    doc = read_yaml_mapping(path, "a suite file")
    unknown = set(doc) - {"sequences", "variants", "config", "seeds"}
    if unknown:
        raise InputError(f"{path}: unknown key {sorted(unknown)[0]!r} (a suite has sequences, variants, config, "
                         "seeds)")
    base = path.resolve().parent
    entries = [{"path": p} for p in sequences] if sequences else doc.get("sequences") or []
    if not isinstance(entries, list) or not entries:
        raise InputError(f"{path}: the suite lists no sequences (give them in the file or with --sequence PATH)")
    # paths from the command line are the user's, relative to where they stand; the file's, to the file
    seq_base = Path.cwd() if sequences else base
    options = _track_options()
    seqs = [_sequence(e, i, seq_base, options, path) for i, e in enumerate(entries)]
    names = [s.name for s in seqs]
    for n in names:
        if names.count(n) > 1:
            raise InputError(f"{path}: two sequences are named {n!r}; give each a distinct `name:`")
    variants = doc.get("variants")
    if isinstance(variants, str):
        variants = [v.strip() for v in variants.split(",") if v.strip()]
    if not variants or not isinstance(variants, list):
        raise InputError(f"{path}: the suite lists no variants (choose from {', '.join(VARIANTS)})")
    for v in variants:
        if variant_path(str(v)) is None:
            raise InputError(f"{path}: unknown variant {v!r}; choose from {', '.join(VARIANTS)} (or a variant "
                             "preset's YAML file)")
    if len(set(variants)) != len(variants):
        raise InputError(f"{path}: a variant is listed twice")
    seeds = doc.get("seeds")
    if seeds is not None and (not isinstance(seeds, list) or not seeds
                              or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in seeds)
                              or len(set(seeds)) != len(seeds)):
        raise InputError(f"{path}: seeds must be a list of distinct integers >= 0")
    config = doc.get("config")
    if config is not None:
        config = _config_ref(str(config), base)
    return Suite(seqs, list(variants), config, seeds, str(path))


def _config_ref(config: str, base: Path) -> str:
    """A preset name as it is, a YAML file relative to the suite made absolute; refused here, before any run starts,
    when there is no such preset or file."""
    if config.endswith((".yaml", ".yml")) and not Path(config).is_absolute():
        config = str(base / config)
    preset_path(config)
    return config


def _sequence(entry, i: int, base: Path, options: set[str], suite: Path) -> Sequence:
    where = f"{suite}: sequence {i + 1}"
    if isinstance(entry, str):
        entry = {"path": entry}
    if not isinstance(entry, dict) or not entry.get("path"):
        raise InputError(f"{where}: each sequence needs a path")
    entry = {k.replace("-", "_"): v for k, v in entry.items()}
    raw = str(entry.pop("path"))
    name = str(entry.pop("name", "") or Path(raw.rstrip("/")).stem or f"seq{i + 1}")
    if "/" in name or name.startswith("."):
        raise InputError(f"{where}: name {name!r} must be a plain folder name")
    gt = entry.pop("gt", None)
    opts = {}
    for key, value in entry.items():
        if key in _RESERVED:
            raise InputError(f"{where}: {key!r} is set by the sweep itself, per run")
        if key not in options:
            raise InputError(f"{where}: {key!r} is not a track option (options: "
                             f"{', '.join(sorted(k for k in options if k not in _RESERVED))})")
        if key in _PATH_OPTIONS:
            value = _absolute(value, base)
        elif key == "config":
            value = _config_ref(str(value), base)
        opts[key] = value
    return Sequence(name, _absolute(raw, base), opts, _absolute(gt, base) if gt is not None else None)


def _absolute(p, base: Path) -> str:
    p = Path(str(p)).expanduser()
    return str(p if p.is_absolute() else base / p)


# -- one run (a Ray task) -------------------------------------------------------------------------------------------

def set_threads(n: int) -> None:
    """Run the compiled kernels on ``n`` threads (PyTorch keeps its own single intra-op thread: rrto_slam.__init__)."""
    import numba

    numba.set_num_threads(max(1, min(n, numba.config.NUMBA_NUM_THREADS)))


def execute(run: RunSpec, run_dir: str, threads: int | None = None, reuse: bool = True) -> dict:
    """Track ``run`` into ``run_dir`` and score it as ``eval`` does. With ``reuse`` (the folder holds a run of this
    request), a complete run of the same ``config_hash`` is kept and an unfinished one continued from its
    checkpoint; anything else is tracked anew. Never raises for the run's own failures: they come back as
    ``status: failed`` with a one-line reason."""
    t0 = time.perf_counter()
    host = socket.gethostname()
    record = {"key": run.key, **run.request(), "run_dir": run_dir, "host": host, "pid": os.getpid()}
    stop = Path(run_dir).parent.parent / STOP_MARKER
    if stop.exists():
        return {**record, "status": "interrupted", "reason": "interrupted", "seconds": 0.0}
    try:
        with _stopped_by(stop):
            return _execute(run, run_dir, record, t0, threads, reuse)
    except KeyboardInterrupt:  # the stop marker seen as the run ended: its run.json says how far it got
        return {**record, "status": "interrupted", "reason": "interrupted", "seconds": time.perf_counter() - t0}


def _execute(run: RunSpec, run_dir: str, record: dict, t0: float, threads: int | None, reuse: bool) -> dict:
    from rrto_slam.pipeline import resume_run, track_sequence
    from rrto_slam.report import evaluate

    host = record["host"]
    if threads:
        set_threads(threads)
    folder = RunFolder(run_dir)
    try:
        for p, what in ((Path(run_dir).parent.parent, "the sweep's output folder"), (Path(run.sequence.path),
                                                                                     "the input")):
            if not p.exists():
                raise InputError(f"{p}: {what} is not visible on worker {host} (no such file or folder; inputs "
                                 "and --out must be on a file system every worker sees)")
        call = run.track_call()
        cfg = make_config(call["config"], call["overrides"], run.variant, **call["settings"])
        want = cfg.fingerprint()
        meta = folder.read_meta()
        same = reuse and meta is not None and meta.get("config_hash") == want
        if same and meta["status"] == "complete":
            record["action"] = "reused"
        elif same and folder.file(CHECKPOINT).is_file() and folder.holder() is None:
            record["action"] = "resumed"
            resume_run(Path(run_dir), progress=False)
        else:
            record["action"] = "tracked"
            src = open_for(run.sequence.path, cfg, **call["input"])
            track_sequence(src, cfg, Path(run_dir), progress=False, overwrite=True)
        meta = folder.meta()
        record.update(status="complete", seconds_per_frame=meta.get("seconds_per_frame"),
                      frames_tracked=meta.get("frames_tracked"), frames_total=meta.get("frames_total"),
                      resumed_at_position=meta.get("resumed_at_position"))
        try:
            record["metrics"] = evaluate(Path(run_dir), Path(run.sequence.gt) if run.sequence.gt else None)
        except InputError as exc:
            record["metrics"], record["note"] = None, f"not scored: {exc}"
    except KeyboardInterrupt:
        record.update(status="interrupted", reason="interrupted")
    except RrtoError as exc:
        record.update(status="failed", reason=_one_line(str(exc)))
    except Exception as exc:  # noqa: BLE001 - a run's own failure is its row, never the sweep's end
        record.update(status="failed", reason=_one_line(f"{type(exc).__name__}: {exc}"))
    record["seconds"] = time.perf_counter() - t0
    return record


@contextlib.contextmanager
def _stopped_by(marker: Path, poll: float = 0.5):
    """While the block runs, a thread watches for the sweep's stop marker and then raises KeyboardInterrupt in the
    task (Ray runs a task in its worker's main thread), which ends the run ``interrupted`` with its checkpoint, as
    Ctrl-C ends ``track``. SIGINT's handler is set to Python's default for it: a worker that inherited SIGINT
    ignored (Ray started from a background shell, ``nohup ray start``) would otherwise never see it."""
    main = threading.current_thread() is threading.main_thread()
    if main:
        previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    done = threading.Event()

    def watch():
        while not done.wait(poll):
            if marker.exists():
                if main:
                    _thread.interrupt_main(signal.SIGINT)
                return

    watcher = threading.Thread(target=watch, name="sweep-stop", daemon=True)
    watcher.start()
    try:
        yield
    finally:
        done.set()
        watcher.join()
        if main:
            signal.signal(signal.SIGINT, previous)


def _one_line(text: str) -> str:
    return " ".join(text.split())[:400]


# -- the sweep -------------------------------------------------------------------------------------------------------

def sweep(suite: Suite, out: Path, address: str | None = None, cpus_per_run: int = 1, resume: bool = False,
          max_retries: int = 3, progress: bool = True) -> dict:
    """Run every run of ``suite`` as a Ray task into ``out``; write sweep.json, table.md / .json, ablation.png.

    ``address``: None starts a local Ray instance sized to this machine (unless this process is already connected
    to one), ``"auto"`` or ``HOST:PORT`` joins a running cluster. Returns table.json's contents. Ctrl-C cancels
    the running tasks (each run keeps its checkpoint), writes the tables of what finished and re-raises."""
    out = Path(out)
    if cpus_per_run < 1:
        raise InputError(f"--cpus-per-run {cpus_per_run}: at least 1")
    _check_out(out, resume)
    if address is None:  # a local instance: every input must be here, checked before Ray takes its seconds to start
        _check_inputs(suite)
    runs = suite.runs()
    import ray

    started = _connect(ray, address)  # before the folder is touched: an unreachable cluster leaves nothing
    try:
        out.mkdir(parents=True, exist_ok=True)
        (out / STOP_MARKER).unlink(missing_ok=True)  # an earlier sweep's Ctrl-C
        records = {r.key: {"key": r.key, **r.request(), "status": "pending"} for r in runs}
        previous = _read_json(out / SWEEP_JSON).get("runs", {}) if resume else {}
        # a folder holding an earlier request of the same name (other options, another path) is tracked anew
        reuse = {r.key: r.key not in previous or _request_of(previous[r.key]) == _request_of(r.request())
                 for r in runs}
        _write_sweep(out, suite, records)
        task = ray.remote(num_cpus=cpus_per_run, max_retries=max_retries)(execute)
        pending = {task.remote(r, str((out / r.key).resolve()), cpus_per_run, reuse[r.key]): r for r in runs}
        slots = max(1, int(ray.cluster_resources().get("CPU", cpus_per_run)) // cpus_per_run)
        bar = _bar(len(runs), progress)
        try:
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
                for ref in done:
                    run = pending.pop(ref)
                    records[run.key] = _collect(ray, ref, run, max_retries)
                    _write_sweep(out, suite, records)
                    bar.update(1)
                failed = sum(r["status"] == "failed" for r in records.values())
                bar.set_postfix(done=len(runs) - len(pending) - failed, running=min(len(pending), slots),
                                failed=failed)
        except KeyboardInterrupt:
            _stop(ray, out, pending, records)
            raise
        finally:
            bar.close()
            _write_sweep(out, suite, records)
            table = write_tables(out, suite, list(records.values()))
    finally:
        if started:
            ray.shutdown()
    return table


def _check_inputs(suite: Suite) -> None:
    for seq in suite.sequences:
        for p, what in ((seq.path, "input"), (seq.gt, "reference (gt)")):
            if p is not None and not Path(p).exists():
                raise InputError(f"{suite.path}: sequence {seq.name!r}: {p}: no such {what} file or folder")


def _check_out(out: Path, resume: bool) -> None:
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: --out must be a folder, this is a file")
    if not out.is_dir() or not any(out.iterdir()):
        return
    if not (out / SWEEP_JSON).is_file():
        raise InputError(f"{out}: the folder holds files that are not a sweep's; give --out a new or empty folder")
    if not resume:
        raise InputError(f"{out}: holds a sweep; pass --resume to continue it (complete runs are kept), or give "
                         "--out a new folder")


def _request_of(record: dict) -> dict:
    return {k: record.get(k) for k in ("sequence", "path", "options", "gt", "variant", "seed", "config")}


def _connect(ray, address: str | None) -> bool:
    """Connect to Ray; True when this call started the instance (and so shuts it down)."""
    if ray.is_initialized():
        return False
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    kwargs = {"include_dashboard": False, "log_to_driver": False, "logging_level": logging.WARNING}
    if address is None:
        ray.init(num_cpus=os.cpu_count(), **kwargs)
    else:
        _check_reachable(address)
        try:
            ray.init(address=address, **kwargs)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            raise InputError(f"--address {address}: cannot join a Ray cluster ({_one_line(str(exc))})") from None
    return True


def _check_reachable(address: str, timeout: float = 5.0) -> None:
    """``HOST:PORT`` must answer within ``timeout`` s: Ray itself retries an unreachable address for minutes."""
    if address == "auto" or address.startswith("ray://"):
        return
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit():
        raise InputError(f"--address {address}: give auto or HOST:PORT (the head's GCS port, 6379 by default)")
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except OSError as exc:
        raise InputError(f"--address {address}: no Ray head answers there ({exc.strerror or exc}); start one with "
                         "`ray start --head` or check the address") from None


def _collect(ray, ref, run: RunSpec, max_retries: int) -> dict:
    from ray.exceptions import RayError, TaskCancelledError, WorkerCrashedError

    base = {"key": run.key, **run.request()}
    try:
        return ray.get(ref)
    except TaskCancelledError:
        return {**base, "status": "interrupted", "reason": "interrupted"}
    except WorkerCrashedError:
        return {**base, "status": "failed", "reason": f"the worker died {max_retries + 1} times (out of memory?)"}
    except RayError as exc:
        return {**base, "status": "failed", "reason": _one_line(f"{type(exc).__name__}: {exc}")}


def _stop(ray, out: Path, pending: dict, records: dict, timeout: float = 120.0) -> None:
    """Ctrl-C: the stop marker ends each running task at its next frame (its run ends ``interrupted``, checkpoint
    kept) and each queued one as it starts; what has not answered within ``timeout`` s (a second Ctrl-C cuts it
    short) is recorded ``interrupted`` and ends with this driver's job."""
    print("rrto-slam: stopping the sweep's runs (their checkpoints are kept; Ctrl-C again to leave at once)",
          file=sys.stderr)
    (out / STOP_MARKER).touch()
    deadline = time.monotonic() + timeout
    try:
        while pending and time.monotonic() < deadline:
            done, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
            for ref in done:
                run = pending.pop(ref)
                records[run.key] = _collect(ray, ref, run, 0)
    except KeyboardInterrupt:
        pass
    for run in pending.values():
        records[run.key] = {"key": run.key, **run.request(), "status": "interrupted", "reason": "interrupted"}


def _bar(total: int, enabled: bool):
    from rrto_slam.progress import progress_bar

    return progress_bar(total, enabled, unit="run", desc="sweep")


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def _write_sweep(out: Path, suite: Suite, records: dict) -> None:
    doc = {"suite": suite.path, "variants": suite.variants, "sequences": [s.name for s in suite.sequences],
           "runs": records}
    write_text_atomic(out / SWEEP_JSON, json.dumps(doc, indent=2, default=str) + "\n")


# -- the table -------------------------------------------------------------------------------------------------------

def aggregate(suite: Suite, records: list[dict]) -> dict:
    """table.json: one row per variant with each sequence's metrics (the mean over its seeds' complete runs) and
    the mean over sequences (only where every sequence has a value), plus every run's record."""
    rows = []
    for variant in suite.variants:
        per_seq = {}
        for seq in suite.sequences:
            mine = [r for r in records if r["variant"] == variant and r["sequence"] == seq.name]
            scored = [r["metrics"] for r in mine if r.get("status") == "complete" and r.get("metrics")]
            cell = {k: _mean([m.get(k) for m in scored]) for k in METRICS}
            cell["runs"] = len(mine)
            cell["complete"] = sum(r.get("status") == "complete" for r in mine)
            cell["failed"] = [r.get("reason") for r in mine if r.get("status") == "failed"]
            cell["seconds_per_frame"] = _mean([r.get("seconds_per_frame") for r in mine
                                               if r.get("status") == "complete"])
            per_seq[seq.name] = cell
        mean = {k: (_mean([c[k] for c in per_seq.values()]) if all(c[k] is not None for c in per_seq.values())
                    else None) for k in METRICS + ["seconds_per_frame"]}
        rows.append({"variant": variant, "sequences": per_seq, "mean": mean})
    return {"suite": suite.path, "sequences": [s.name for s in suite.sequences], "variants": suite.variants,
            "rows": rows, "runs": sorted(records, key=lambda r: r["key"])}


def _mean(values: list) -> float | None:
    """The mean, or None when there is nothing to average or a value is missing."""
    if not values or any(v is None or (isinstance(v, float) and math.isnan(v)) for v in values):
        return None
    return sum(float(v) for v in values) / len(values)


def write_tables(out: Path, suite: Suite, records: list[dict]) -> dict:
    table = aggregate(suite, records)
    write_text_atomic(out / TABLE_JSON, json.dumps(table, indent=2, default=str) + "\n")
    write_text_atomic(out / TABLE_MD, format_markdown(table))
    if any(c["ate_rmse"] is not None for row in table["rows"] for c in row["sequences"].values()):
        plot_ablation(out / ABLATION_PNG, table)
    return table


def _cell(cell: dict, key: str, fmt: str) -> str:
    if cell.get(key) is not None:
        return fmt.format(cell[key])
    if cell.get("failed"):
        return "failed"
    return "–"


def _section(table: dict, title: str, note: str, columns: list) -> list[str]:
    seqs = table["sequences"]
    head = [f"{s} {h}" for s in seqs for _, h, _ in columns] + [f"mean {h}" for _, h, _ in columns]
    lines = [f"## {title}", "", note, "", "| variant | " + " | ".join(head) + " |", "|---|" + "---|" * len(head)]
    for row in table["rows"]:
        cells = [_cell(row["sequences"][s], k, f) for s in seqs for k, _, f in columns]
        cells += [_cell(row["mean"], k, f) for k, _, f in columns]
        lines.append(f"| {row['variant']} | " + " | ".join(cells) + " |")
    return lines + [""]


def format_markdown(table: dict) -> str:
    runs = table["runs"]
    n_done = sum(r.get("status") == "complete" for r in runs)
    lines = [f"# rrto-slam sweep: {Path(table['suite']).name if table['suite'] else 'suite'}", "",
             f"{n_done} of {len(runs)} runs complete. Each cell is `rrto-slam eval` of the run folder (the mean over "
             "seeds where the suite has several); a mean over sequences is given where every sequence has a value.",
             ""]
    lines += _section(table, "Trajectory", "ATE after Sim(3) alignment; RPE over consecutive frames (RMSE).",
                      TRAJECTORY_COLUMNS)
    lines += _section(table, "Paper protocol", "CF-3DGS protocol: normalised trajectories, RPE_t x100, RPE_r in "
                      "degrees, means.", PAPER_COLUMNS)
    if any(c["psnr"] is not None for row in table["rows"] for c in row["sequences"].values()):
        lines += _section(table, "Novel views", "Held-out frames (`--eval-views`).", VIEW_COLUMNS)
    lines += ["## Runs", "", "| run | status | frames | s/frame | note |", "|---|---|---|---|---|"]
    for r in runs:
        frames = f"{r['frames_tracked']}/{r['frames_total']}" if r.get("frames_total") else "–"
        spf = f"{r['seconds_per_frame']:.2f}" if r.get("seconds_per_frame") is not None else "–"
        note = r.get("reason") or r.get("note") or r.get("action", "")
        if r.get("resumed_at_position"):
            note += f" (resumed at frame position {r['resumed_at_position']})"
        lines.append(f"| {r['key']} | {r.get('status')} | {frames} | {spf} | {note.replace('|', '/')} |")
    return "\n".join(lines) + "\n"


def plot_ablation(path: Path, table: dict) -> None:
    """ATE per sequence, one bar per variant (failed runs: no bar)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    seqs, rows = table["sequences"], table["rows"]
    x = np.arange(len(seqs))
    width = 0.8 / max(len(rows), 1)
    fig, ax = plt.subplots(figsize=(max(6.0, 2.0 + 0.4 * len(seqs) * len(rows)), 4.5))
    for i, row in enumerate(rows):
        vals = [row["sequences"][s]["ate_rmse"] for s in seqs]
        ax.bar(x + (i - (len(rows) - 1) / 2) * width, [np.nan if v is None else v for v in vals], width,
               label=row["variant"])
    ax.set_xticks(x, seqs, rotation=20 if len(seqs) > 4 else 0)
    ax.set_ylabel("ATE RMSE (m, Sim(3))")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8, ncol=2)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
