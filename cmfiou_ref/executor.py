"""Per-frame work on an executor: `serial`, a `local` process pool, or a `dask` cluster.

A KITTI tree is thousands of independent frames, so every per-frame command (synth, pseudo; detect and
eval-robustness when they exist) describes one frame's work as a *frame job* and hands the frame ids to
`run_frames`, which schedules them on the chosen executor, shows one progress bar, keeps a run manifest
and reports the frames that failed.

A frame job is a small picklable object (a module-level dataclass of plain fields; it travels to the
worker processes, so it holds paths and parameters, never arrays):

    name    str   the manifest's name: <root>/.cmfiou_manifest/<name>.jsonl
    root    str   the folder every output path is relative to (a shared filesystem for a cluster)
    params  dict  JSON: what the outputs depend on besides the frame id (seed, format, ...). A rerun
                  with other params starts a fresh manifest, so nothing stale is ever skipped.
    outputs(frame_id) -> list[str]  the files (relative to root) the frame writes
    inputs(frame_id) -> list[str]   optional: the files it reads (a changed input reruns the frame)
    __call__(frame_id) -> dict      compute the frame, write its outputs atomically (cmfiou_ref.npz
                                    helpers; the data/ writers already are), return JSON stats

A command joins with two lines, one in each of its functions:

    def add_arguments(p):  ...; executor.add_arguments(p)
    def run(args):         report = executor.run_frames(Job(...), ids, args); ...; return report.exit_status

`detect` will be `DetectJob(root=out, params={"checkpoint_sha256", "config"})` with outputs
[f"{fid}.txt"] (one KITTI results file per frame; the evaluation after it reads them in frame-id order);
`eval-robustness` will run one task per (corruption, frame) with ids like "fog-3/000123" (ids are any
strings usable in a path). Neither needs anything else from this module.

Executors (`--executor`):
  serial  the frames one after the other in this process (the default; numba/OpenCV threads as usual).
  local   a pool of `--workers N` processes on this machine (default: its cores), started with "spawn".
          A worker killed mid-frame (SIGKILL, the OOM killer) breaks Python's pool: the pool is
          restarted and the frames it was running are retried one at a time, so a frame that kills its
          worker every time is found and reported (after MAX_CRASHES crashes) while the others finish.
  dask    dask.distributed (the optional extra `[dask]`, imported only here): `--scheduler
          tcp://HOST:PORT` joins a running cluster (its workers must import cmfiou_ref and see `root`),
          `--workers N` starts a LocalCluster of N single-threaded worker processes (default: cores).
          Dask reruns the task of a killed worker elsewhere (its nanny restarts the worker) and gives
          up on a frame after `distributed.scheduler.allowed-failures` (default 3) deaths.
  In the local and dask workers every frame runs with `--threads-per-worker` numba/OpenCV threads
  (default 1: the parallelism is over frames). Tasks are single frames: the measured scheduler
  overhead (cmfiou-ref bench --ops executor) is milliseconds against a frame's fraction of a second.

Run manifest (`<root>/.cmfiou_manifest/<name>.jsonl`, written by the driver only): a header line
{"cmfiou_ref_manifest": 1, "name", "params"} then one JSON line per finished frame
{"frame", "inputs": {path: {"size", "sha256"}}, "outputs": {...}, "stats"}, appended with one write.
A rerun skips a frame whose recorded inputs and outputs are all on disk with the recorded size and
sha256 (checked by the worker, so a cluster checks in parallel) and recomputes every other frame;
`--force` recomputes all.
A driver killed mid-append leaves at most a torn last line, which the next run drops; on opening, the
manifest is rewritten atomically (header + the valid records in frame order), and again when the run
ends, so a finished manifest is the same bytes whatever the executor and the completion order.

Determinism: a frame's outputs depend on (params, frame id) only: randomness per frame comes from
numpy.random.default_rng([seed, frame]) (data.synthetic), kernels are bit-identical for any thread
count, so the files are byte-identical whatever the executor, the worker count and the completion
order. Aggregates (report.stats, synth's ImageSets) are ordered by frame id, never by completion.

Faults: every output is written to a temporary file and renamed, so no output is ever half-written; a
worker killed mid-write can leave a temporary `.<name>.<random>.tmp` beside it, which the driver removes
when the run ends. A frame that raises (a corrupt file: KittiFormatError, InputError, ...) is recorded
as failed with its reason; the other frames complete, the failures are listed by id at the end, and
`report.exit_status` is 1 (the CLI's 2 stays "the command could not run at all"). A driver stopped by
SIGTERM closes its pool or cluster; one killed by SIGKILL leaves no workers behind either (a local
worker exits when its parent is gone, LocalCluster workers when their scheduler is).

Jobs and results travel between processes pickled (multiprocessing, Dask's cloudpickle), as those
libraries do; nothing pickled is ever written to disk (outputs are the data/ formats, the manifest JSON).
"""

from __future__ import annotations

import collections
import contextlib
import json
import os
import sys
import time
import uuid
from concurrent.futures import FIRST_COMPLETED, wait
from dataclasses import dataclass, field
from typing import Callable, Dict, Iterator, List, Optional, Sequence

from .checks import InputError
from .npz import atomic_write_text, sha256_file

EXECUTORS = ("serial", "local", "dask")
MANIFEST_VERSION = 1
MANIFEST_DIR = ".cmfiou_manifest"
MAX_CRASHES = 3  # local pool: a frame that killed its worker this many times (running alone) fails

DASK_MISSING = ("--executor dask needs the optional extra [dask]: pip install 'cmfiou-ref[dask]' "
                "(or pip install 'dask[distributed]')")


class ExtraMissingError(InputError):
    """An optional extra (here `[dask]`) is needed and not installed; the message names it."""


# ----------------------------------------------------------------------------------------------
# options


@dataclass(frozen=True)
class ExecutorOptions:
    executor: str = "serial"
    workers: Optional[int] = None        # local / dask LocalCluster: processes (None: this machine's cores)
    scheduler: Optional[str] = None      # dask: address of a running scheduler
    dashboard: bool = False              # dask: print the dashboard address
    threads_per_worker: int = 1          # numba / OpenCV threads per frame in local and dask workers
    force: bool = False                  # ignore the manifest
    progress: bool = True                # the tqdm bar (stderr)

    def __post_init__(self):
        if self.executor not in EXECUTORS:
            raise InputError(f"--executor: expected one of {list(EXECUTORS)}, got {self.executor!r}")
        if self.workers is not None and (not isinstance(self.workers, int) or self.workers < 1):
            raise InputError(f"--workers: expected an integer >= 1, got {self.workers!r}")
        if self.workers is not None and self.executor == "serial":
            raise InputError("--workers: applies to --executor local or dask, not serial")
        if self.scheduler is not None and self.executor != "dask":
            raise InputError(f"--scheduler: applies to --executor dask only (got --executor {self.executor})")
        if self.scheduler is not None and self.workers is not None:
            raise InputError("--scheduler and --workers: give one (join a cluster, or start a LocalCluster)")
        if self.dashboard and self.executor != "dask":
            raise InputError(f"--dashboard: applies to --executor dask only (got --executor {self.executor})")
        if not isinstance(self.threads_per_worker, int) or self.threads_per_worker < 1:
            raise InputError(f"--threads-per-worker: expected an integer >= 1, got {self.threads_per_worker!r}")


def add_arguments(p) -> None:
    """Add the executor flags to a sub-command's argparse parser."""
    g = p.add_argument_group("executor (per-frame work; see cmfiou_ref/executor.py)")
    g.add_argument("--executor", choices=EXECUTORS, default="serial",
                   help="serial (default): one frame after the other; local: a process pool on this "
                        "machine; dask: dask.distributed (extra [dask])")
    g.add_argument("--workers", type=int, default=None, metavar="N",
                   help="local: N worker processes; dask: start a LocalCluster of N workers "
                        "(default: this machine's cores)")
    g.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                   help="dask: join the running cluster at this scheduler address")
    g.add_argument("--dashboard", action="store_true", help="dask: print the dashboard address")
    g.add_argument("--threads-per-worker", type=int, default=1, metavar="T",
                   help="numba/OpenCV threads per frame in local and dask workers (default 1)")
    g.add_argument("--force", action="store_true",
                   help="recompute every frame, ignoring the run manifest (default: skip frames whose "
                        "inputs and outputs still match the manifest, size and sha256 checked)")
    g.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")


def options_from_args(args) -> ExecutorOptions:
    return ExecutorOptions(executor=args.executor, workers=args.workers, scheduler=args.scheduler,
                           dashboard=args.dashboard, threads_per_worker=args.threads_per_worker,
                           force=args.force, progress=args.progress)


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # macOS, Windows
        return os.cpu_count() or 1


# ----------------------------------------------------------------------------------------------
# the task (runs in the worker)


def _limit_threads(threads: Optional[int]) -> None:
    # numba's thread count is per calling thread (Dask runs tasks on a pool thread), so set it per task
    if threads is None:
        return
    import numba

    numba.set_num_threads(max(1, min(int(threads), numba.config.NUMBA_NUM_THREADS)))
    try:
        import cv2

        cv2.setNumThreads(int(threads))
    except ImportError:
        pass


def _describe(root: str, paths: Sequence[str], what: str) -> Dict[str, dict]:
    out = {}
    for rel in paths:
        full = os.path.join(root, rel)
        if not os.path.isfile(full):
            if what == "input":
                raise FileNotFoundError(f"{full}: missing input")
            raise RuntimeError(f"the frame job did not write its output {rel}")
        out[rel] = {"size": os.path.getsize(full), "sha256": sha256_file(full)}
    return out


def verify_record(root: str, record: dict) -> bool:
    """True when every input and output of a manifest record is on disk with the recorded size and sha256."""
    for rel, meta in list(record.get("inputs", {}).items()) + list(record.get("outputs", {}).items()):
        full = os.path.join(root, rel)
        try:
            if os.path.getsize(full) != meta["size"] or sha256_file(full) != meta["sha256"]:
                return False
        except OSError:  # missing or unreadable: recompute the frame
            return False
    return True


def _reason(e: BaseException) -> str:
    """One line: the exception's type and message; for an unexpected (non-data) error, where it rose."""
    msg = " ".join(str(e).split()) or "(no message)"
    text = f"{type(e).__name__}: {msg}"
    if not isinstance(e, (ValueError, OSError)):
        tb = e.__traceback__
        while tb is not None and tb.tb_next is not None:
            tb = tb.tb_next
        if tb is not None:
            text += f" (at {os.path.basename(tb.tb_frame.f_code.co_filename)}:{tb.tb_lineno})"
    return text


def run_task(job, frame_id: str, expected: Optional[dict], threads: Optional[int]) -> dict:
    """One frame, on whichever process runs it. Never raises: returns {"frame", "status", ...} with
    status "skipped" (the manifest's record verified on disk), "done" (+ "record") or "failed" (+ "reason")."""
    _limit_threads(threads)
    if expected is not None and verify_record(job.root, expected):
        return {"frame": frame_id, "status": "skipped", "record": expected}
    try:
        # inputs are digested first: the record then says which input bytes the outputs came from
        inputs = _describe(job.root, job.inputs(frame_id), "input") if hasattr(job, "inputs") else {}
        cpu0 = time.process_time()
        stats = job(frame_id)
        cpu = time.process_time() - cpu0
        record = {"frame": frame_id, "inputs": inputs, "outputs": _describe(job.root, job.outputs(frame_id), "output"),
                  "stats": dict(stats or {})}
        json.dumps(record)  # a job returning non-JSON stats is a bug: report it on this frame
    except Exception as e:  # noqa: BLE001 (every failure is reported by frame id; the others go on)
        return {"frame": frame_id, "status": "failed", "reason": _reason(e)}
    # cpu_s (this process's CPU time in the job) stays out of the record: the manifest is deterministic
    return {"frame": frame_id, "status": "done", "record": record, "cpu_s": cpu}


def _failed(frame_id: str, reason: str) -> dict:
    return {"frame": frame_id, "status": "failed", "reason": reason}


# ----------------------------------------------------------------------------------------------
# manifest


class Manifest:
    """The run manifest of one job (see the module docstring). Only the driver writes it."""

    def __init__(self, root: str, name: str, params: dict, force: bool = False):
        self.path = os.path.join(root, MANIFEST_DIR, f"{name}.jsonl")
        # through JSON and back, so it compares equal to the header read from the file (tuples -> lists)
        self.header = json.loads(json.dumps({"cmfiou_ref_manifest": MANIFEST_VERSION, "name": name, "params": params}))
        self.note = None
        self.records: Dict[str, dict] = {} if force else self._load()
        # drops a torn last line and duplicates, and starts a fresh file when the params differ (then
        # the loaded records were already discarded)
        self.compact()

    def compact(self) -> None:
        """Rewrite the file atomically: the header, then one line per frame in frame-id order. At the end
        of a run this makes the manifest itself the same bytes whatever the completion order."""
        lines = [json.dumps(self.header, sort_keys=True)]
        lines += [json.dumps(self.records[k], sort_keys=True) for k in sorted(self.records)]
        atomic_write_text(self.path, "\n".join(lines) + "\n")

    def _load(self) -> Dict[str, dict]:
        try:
            with open(self.path, "rb") as f:
                data = f.read()
        except FileNotFoundError:
            return {}
        lines = data.split(b"\n")
        complete, torn = lines[:-1], lines[-1]  # no trailing newline: the last append was cut short
        del torn
        if not complete:
            return {}
        try:
            header = json.loads(complete[0])
        except ValueError:
            raise InputError(f"{self.path}:1: not a run manifest header; delete the file or use --force") from None
        if header != self.header:
            self.note = f"{self.path}: made with other parameters; starting a fresh manifest"
            return {}
        records = {}
        for i, line in enumerate(complete[1:], start=2):
            try:
                r = json.loads(line)
                fid, outputs = r["frame"], r["outputs"]
                if not isinstance(fid, str) or not isinstance(outputs, dict):
                    raise ValueError
            except (ValueError, KeyError, TypeError):
                raise InputError(f"{self.path}:{i}: not a manifest record; delete the file or use --force") from None
            records[fid] = r
        return records

    def append(self, record: dict) -> None:
        self.records[record["frame"]] = record
        line = (json.dumps(record, sort_keys=True) + "\n").encode("utf-8")
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o666)
        try:
            # one write of one line: a killed driver tears at most this line. No fsync: a killed process
            # loses nothing from the page cache, and a record lost to a power cut only reruns its frame
            # (outputs are fsynced before their rename, and a rerun verifies size and sha256 anyway)
            os.write(fd, line)
        finally:
            os.close(fd)


# ----------------------------------------------------------------------------------------------
# executors: each yields run_task outcomes in completion order


class _SerialExecutor:
    label = "serial"

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def run(self, job, tasks: List[tuple]) -> Iterator[dict]:
        for fid, expected in tasks:
            yield run_task(job, fid, expected, None)


def _init_pool_worker():
    import signal
    import threading

    # a Ctrl-C in the terminal goes to the whole process group: let the driver shut the pool down
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # a driver killed with SIGKILL cannot stop its pool: a worker whose parent is gone exits by itself
    parent = os.getppid()

    def watch():
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, name="cmfiou-parent-watch", daemon=True).start()


class _LocalExecutor:
    """concurrent.futures.ProcessPoolExecutor ("spawn") with `workers` frames in flight at most, so the
    frames lost with a killed worker are exactly the ones in flight."""

    def __init__(self, workers: int, threads: int):
        self.workers = workers
        self.threads = threads
        self.label = f"local ({workers} worker{'s' if workers != 1 else ''})"
        self._pool = None

    def _new_pool(self):
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        return ProcessPoolExecutor(max_workers=self.workers, mp_context=multiprocessing.get_context("spawn"),
                                   initializer=_init_pool_worker)

    def __enter__(self):
        self._pool = self._new_pool()
        return self

    def __exit__(self, *exc):
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        return False

    def run(self, job, tasks: List[tuple]) -> Iterator[dict]:
        from concurrent.futures.process import BrokenProcessPool

        expected = dict(tasks)
        queue = collections.deque(fid for fid, _ in tasks)
        alone_first = collections.deque()  # frames in flight when a worker died: rerun one at a time
        crashes = collections.Counter()
        inflight = {}
        while queue or alone_first or inflight:
            broken = False
            source = alone_first if alone_first else queue
            limit = 1 if alone_first else self.workers
            while source and len(inflight) < limit:
                fid = source.popleft()
                try:
                    inflight[self._pool.submit(run_task, job, fid, expected[fid], self.threads)] = fid
                except BrokenProcessPool:  # a worker died since the last wait: this frame never started
                    source.appendleft(fid)
                    broken = True
                    break
            if not broken:
                done, _ = wait(list(inflight), return_when=FIRST_COMPLETED)
            else:
                done = set()
            finished, lost = [], []
            for fut in done:
                fid = inflight.pop(fut)
                try:
                    finished.append(fut.result())
                except BrokenProcessPool:
                    lost.append(fid)
            yield from finished
            if not (broken or lost):
                continue
            # the pool is broken: every other frame in flight fails with it (or finished just before)
            finished = []
            for fut, fid in list(inflight.items()):
                try:
                    finished.append(fut.result())
                except BrokenProcessPool:
                    lost.append(fid)
            inflight.clear()
            yield from finished
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = self._new_pool()
            for fid in sorted(lost):
                if len(lost) == 1:  # it was the only frame lost: it is the one whose worker died
                    crashes[fid] += 1
                if crashes[fid] >= MAX_CRASHES:
                    yield _failed(fid, f"its worker process died {crashes[fid]} times while running it "
                                       f"(killed by a signal or crashed)")
                else:
                    alone_first.append(fid)


def import_distributed():
    """`distributed`, or ExtraMissingError naming the extra `[dask]`."""
    try:
        import distributed
    except ImportError as e:
        raise ExtraMissingError(f"{DASK_MISSING}; import failed: {e}") from None
    return distributed


class _DaskExecutor:
    def __init__(self, workers: Optional[int], scheduler: Optional[str], dashboard: bool, threads: int):
        self.workers = workers
        self.scheduler = scheduler
        self.dashboard = dashboard
        self.threads = threads
        self.client = None
        self.cluster = None
        self.label = f"dask ({scheduler})" if scheduler else f"dask (LocalCluster, {workers or _cores()} workers)"

    def __enter__(self):
        distributed = import_distributed()
        try:
            if self.scheduler:
                self.client = distributed.Client(self.scheduler, timeout="30s")
            else:
                import dask

                # Dask's nanny starts workers with MALLOC_TRIM_THRESHOLD_=65536, so glibc hands every
                # freed frame buffer back to the OS and the next frame faults it in again: +60 % CPU
                # per pseudo frame (measured). Our LocalCluster's workers keep glibc's default.
                with dask.config.set({"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}):
                    self.cluster = distributed.LocalCluster(
                        n_workers=self.workers or _cores(), threads_per_worker=1, processes=True,
                        dashboard_address=":8787" if self.dashboard else ":0")  # :0: no clash with another
                self.client = distributed.Client(self.cluster)
        except BaseException:
            self.__exit__(None, None, None)
            raise
        if self.dashboard:
            link = self.client.dashboard_link
            try:
                import bokeh  # noqa: F401 (distributed serves the dashboard only with bokeh installed)
                hint = ""
            except ImportError:
                hint = " (the page needs bokeh: pip install bokeh)"
            print(f"Dask dashboard: {link}{hint}", file=sys.stderr, flush=True)
        return self

    def __exit__(self, *exc):
        if self.client is not None:
            self.client.close()
            self.client = None
        if self.cluster is not None:
            self.cluster.close()
            self.cluster = None
        return False

    def run(self, job, tasks: List[tuple]) -> Iterator[dict]:
        from distributed import as_completed

        token = uuid.uuid4().hex[:12]  # keys unique per run: a shared cluster may hold an earlier run's
        frame_of = {}
        for fid, expected in tasks:
            fut = self.client.submit(run_task, job, fid, expected, self.threads, pure=False,
                                     key=f"cmfiou-{job.name}-{fid}-{token}")
            frame_of[fut] = fid
        # completed futures come in batches; one gather per batch fetches their results (one round trip
        # per batch, not per frame). Not as_completed(with_results=True): its one gather per future can
        # trip tornado's write buffer under many small tasks and then never yield the rest.
        for batch in as_completed(list(frame_of)).batches():
            ok = [f for f in batch if f.status == "finished"]
            results = dict(zip(ok, self.client.gather(ok))) if ok else {}
            for fut in batch:
                fid = frame_of.pop(fut)
                if fut in results:
                    out = results[fut]
                else:
                    e = fut.exception()
                    if type(e).__name__ == "KilledWorker":  # its workers kept dying
                        out = _failed(fid, "its worker died while running it, on every allowed retry "
                                           f"(dask KilledWorker: {e})")
                    else:  # run_task never raises: a transport or serialisation error, a cancellation
                        out = _failed(fid, _reason(e))
                fut.release()
                yield out


def open_executor(options: ExecutorOptions):
    """A context manager with `.run(job, [(frame_id, expected_record_or_None)]) -> outcomes` and
    `.label`; reusable for several runs (the bench and the tests keep one pool/cluster across runs)."""
    if options.executor == "serial":
        return _SerialExecutor()
    if options.executor == "local":
        return _LocalExecutor(options.workers or _cores(), options.threads_per_worker)
    return _DaskExecutor(options.workers, options.scheduler, options.dashboard, options.threads_per_worker)


# ----------------------------------------------------------------------------------------------
# the driver


@dataclass
class RunReport:
    """What a run did. `records` holds the manifest record of every finished frame (computed now or
    skipped as complete), `failed` the reason of every failed frame; `stats` reads in frame-id order."""

    frame_ids: List[str]
    executor: str
    records: Dict[str, dict] = field(default_factory=dict)
    computed: List[str] = field(default_factory=list)
    skipped: List[str] = field(default_factory=list)
    failed: Dict[str, str] = field(default_factory=dict)
    seconds: float = 0.0
    cpu_seconds: Dict[str, float] = field(default_factory=dict)  # computed frames: CPU time of the job

    @property
    def exit_status(self) -> int:
        return 1 if self.failed else 0

    def stats(self, key: str) -> list:
        """The stat `key` of every finished frame, in the order of `frame_ids`."""
        return [self.records[f]["stats"].get(key) for f in self.frame_ids if f in self.records]

    def summary(self) -> str:
        return (f"{self.executor}: {len(self.frame_ids)} frames, {len(self.computed)} computed, "
                f"{len(self.skipped)} skipped (complete in the manifest), {len(self.failed)} failed, "
                f"{self.seconds:.1f} s")


def _remove_stale_temporaries(root: str, job, frame_ids: Sequence[str]) -> int:
    # atomic_write_bytes names its temporary ".<basename>.<random>.tmp" beside the target
    by_dir = collections.defaultdict(set)
    for fid in frame_ids:
        for rel in job.outputs(fid):
            full = os.path.join(root, rel)
            by_dir[os.path.dirname(full)].add(os.path.basename(full))
    removed = 0
    for folder, names in by_dir.items():
        try:
            entries = os.listdir(folder)
        except FileNotFoundError:
            continue
        for e in entries:
            if e.startswith(".") and e.endswith(".tmp"):
                base = e[1:-4].rsplit(".", 1)[0]
                if base in names:
                    try:
                        os.unlink(os.path.join(folder, e))
                        removed += 1
                    except FileNotFoundError:
                        pass
    return removed


def _check_ids(frame_ids) -> List[str]:
    ids = [str(f) for f in frame_ids]
    seen = set()
    for f in ids:
        if not f or f in seen or os.path.isabs(f) or ".." in f.split("/"):
            raise InputError(f"frame ids: {f!r} is empty, repeated or not a relative name")
        seen.add(f)
    return ids


def run_frames(job, frame_ids: Sequence[str], args=None, options: Optional[ExecutorOptions] = None,
               executor=None, log: Callable[[str], None] = None) -> RunReport:
    """Run `job` over `frame_ids` (see the module docstring) and return the RunReport.

    Give the parsed CLI `args` (flags of `add_arguments`), or `options`; `executor` (an entered
    `open_executor(...)`) reuses a running pool or cluster. Failures are listed on stderr at the end.
    """
    if options is None:
        options = options_from_args(args) if args is not None else ExecutorOptions()
    log = log or (lambda s: print(s, file=sys.stderr, flush=True))
    ids = _check_ids(frame_ids)
    manifest = Manifest(job.root, job.name, job.params, force=options.force)
    if manifest.note:
        log(manifest.note)
    tasks = [(fid, manifest.records.get(fid)) for fid in ids]
    report = RunReport(ids, executor.label if executor is not None else "")
    t0 = time.perf_counter()
    with _sigterm_as_exit():
        _drive(job, tasks, options, executor, manifest, report)
    manifest.compact()
    _remove_stale_temporaries(job.root, job, ids)
    report.computed.sort()
    report.skipped.sort()
    report.failed = {k: report.failed[k] for k in sorted(report.failed)}
    report.seconds = time.perf_counter() - t0
    for fid, reason in report.failed.items():
        log(f"frame {fid} failed: {reason}")
    if report.failed:
        log(f"{len(report.failed)} of {len(ids)} frames failed (listed above); the others are complete. "
            f"Fix the inputs and rerun the same command: finished frames are skipped.")
    return report


@contextlib.contextmanager
def _sigterm_as_exit():
    """SIGTERM (a batch system's stop, `kill PID`) raises SystemExit in the driver, so the finally blocks
    close the pool or the cluster instead of leaving its worker processes behind."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise SystemExit(128 + signum)

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _drive(job, tasks, options: ExecutorOptions, executor, manifest: Manifest, report: RunReport) -> None:
    """Run the tasks on the executor (opened and closed here unless given), fill the report, append
    every computed frame to the manifest, and move the one progress bar."""
    from tqdm import tqdm

    ctx = executor if executor is not None else open_executor(options)
    owned = executor is None
    if owned:
        ctx.__enter__()  # before the bar, so a dashboard address is not drawn over
    try:
        report.executor = ctx.label
        bar = tqdm(total=len(tasks), unit="frame", desc=job.name, disable=not options.progress or not tasks,
                   file=sys.stderr, mininterval=0.5, dynamic_ncols=True)
        try:
            for out in ctx.run(job, tasks):
                fid = out["frame"]
                if out["status"] == "failed":
                    report.failed[fid] = out["reason"]
                else:
                    report.records[fid] = out["record"]
                    if out["status"] == "done":
                        manifest.append(out["record"])
                        report.computed.append(fid)
                        report.cpu_seconds[fid] = out["cpu_s"]
                    else:
                        report.skipped.append(fid)
                bar.update(1)
                if report.failed:
                    bar.set_postfix(failed=len(report.failed), refresh=False)
        finally:
            bar.close()
    finally:
        if owned:
            ctx.__exit__(*sys.exc_info())
