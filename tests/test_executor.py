"""cmfiou_ref.executor: byte-identical outputs on every executor, the run manifest (resume, verify,
torn lines), killed workers, a killed driver, corrupt frames reported by id.

Real frames (synth, pseudo) are the synthetic generator's (about 0.3 s each); the manifest logic runs on
a toy job writing a few bytes per frame. The Dask tests share one LocalCluster(2 workers, processes)
and skip only when the extra [dask] (`distributed`) is not installed. Every run that could hang (worker
processes, a cluster) goes through `_deadline`, and clusters and pools are closed in finally blocks.
"""

from __future__ import annotations

import faulthandler
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np
import pytest

from cmfiou_ref import executor as ex
from cmfiou_ref.cli import main
from cmfiou_ref.commands.pseudo import PseudoJob
from cmfiou_ref.npz import atomic_write_text

FRAMES = 3
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

try:
    import distributed  # noqa: F401
    HAVE_DASK = True
except ImportError:
    HAVE_DASK = False
needs_dask = pytest.mark.skipif(not HAVE_DASK, reason="the extra [dask] (dask.distributed) is not installed")


# ----------------------------------------------------------------------------------------------
# helpers


def _deadline(fn, seconds=120.0):
    """fn() in a thread; a run past `seconds` fails the test instead of hanging the session (and arms
    faulthandler to end the process if the stuck workers also block interpreter exit)."""
    box = {}

    def target():
        try:
            box["value"] = fn()
        except BaseException as e:  # noqa: BLE001 (re-raised in the test's thread)
            box["error"] = e

    t = threading.Thread(target=target, daemon=True)
    t.start()
    t.join(seconds)
    if t.is_alive():
        faulthandler.dump_traceback_later(60, exit=True)
        pytest.fail(f"executor run still going after {seconds} s (hung workers?)")
    if "error" in box:
        raise box["error"]
    return box.get("value")


def _tree(root, manifests=True):
    """{relative path: bytes} of every file under root (the run manifests too, unless told)."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = [d for d in dirnames if manifests or d != ex.MANIFEST_DIR]
        for f in filenames:
            p = os.path.join(dirpath, f)
            with open(p, "rb") as fh:
                out[os.path.relpath(p, root)] = fh.read()
    return out


def _copy_inputs(src, dst):
    """A copy of a synthetic tree without the manifests (pseudo will write into it)."""
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns(ex.MANIFEST_DIR))
    return str(dst)


def _manifest_records(path):
    with open(path, "rb") as f:
        lines = f.read().split(b"\n")[1:-1]
    return [json.loads(x) for x in lines]


def _temporaries(root):
    return [os.path.join(d, f) for d, _, fs in os.walk(root) for f in fs if f.endswith(".tmp")]


@dataclass(frozen=True)
class ToyJob:
    """A cheap deterministic frame job: out/<fid>.txt from default_rng([seed, frame]) and in/<fid>.txt."""

    root: str
    seed: int = 0
    name: str = "toy"

    @property
    def params(self):
        return {"seed": self.seed}

    def inputs(self, fid):
        return [f"in/{fid}.txt"]

    def outputs(self, fid):
        return [f"out/{fid}.txt"]

    def __call__(self, fid):
        with open(os.path.join(self.root, "in", f"{fid}.txt")) as f:
            text = f.read()
        if text.startswith("corrupt"):
            raise ValueError(f"in/{fid}.txt: corrupt input")
        x = np.random.default_rng([self.seed, int(fid)]).standard_normal(3)
        atomic_write_text(os.path.join(self.root, "out", f"{fid}.txt"), text + repr(x.tolist()) + "\n")
        return {"n": int(fid)}


def _toy_tree(root, n=5):
    os.makedirs(os.path.join(root, "in"), exist_ok=True)
    ids = [f"{i:06d}" for i in range(n)]
    for fid in ids:
        atomic_write_text(os.path.join(root, "in", f"{fid}.txt"), f"frame {fid}\n")
    return ids


class _Wrapping:
    """A frame job that is `self.inner` but for what its __call__ does first."""

    @property
    def name(self):
        return self.inner.name

    @property
    def root(self):
        return self.inner.root

    @property
    def params(self):
        return self.inner.params

    def inputs(self, fid):
        return self.inner.inputs(fid)

    def outputs(self, fid):
        return self.inner.outputs(fid)


@dataclass(frozen=True)
class KillOnceJob(_Wrapping):
    """Wraps a job: the first time frame `victim` runs, leave a half-written temporary (named as
    npz.atomic_write_bytes names its own) and SIGKILL the process running it; a marker file records it."""

    inner: object
    marker_dir: str
    victim: str

    def __call__(self, fid):
        if fid == self.victim:
            try:
                fd = os.open(os.path.join(self.marker_dir, f"killed-{fid}"), os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except FileExistsError:
                pass
            else:
                os.close(fd)
                target = os.path.join(self.root, self.outputs(fid)[0])
                os.makedirs(os.path.dirname(target), exist_ok=True)
                with open(os.path.join(os.path.dirname(target), "." + os.path.basename(target) + ".k1ll3d00.tmp"),
                          "wb") as f:
                    f.write(b"half a file")
                os.kill(os.getpid(), signal.SIGKILL)
        return self.inner(fid)


# ----------------------------------------------------------------------------------------------
# fixtures: the serial baselines and one Dask cluster


@pytest.fixture(scope="module")
def synth_serial(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("synth_serial"))
    assert main(["synth", "--out", root, "--frames", str(FRAMES), "--seed", "3", "--no-progress"]) == 0
    return root


@pytest.fixture(scope="module")
def pseudo_serial(synth_serial, tmp_path_factory):
    root = _copy_inputs(synth_serial, tmp_path_factory.mktemp("pseudo") / "serial")
    assert main(["pseudo", "--data", root, "--format", "both", "--no-progress"]) == 0
    return root


@pytest.fixture(scope="module")
def cluster():
    if not HAVE_DASK:
        pytest.skip("the extra [dask] (dask.distributed) is not installed")
    import logging

    from distributed import LocalCluster

    c = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                     silence_logs=logging.ERROR)
    try:
        yield c
    finally:
        c.close()


@pytest.fixture(scope="module")
def local_pool():
    """One local pool (2 spawned workers) shared by the tests that do not kill its workers."""
    pool = ex.open_executor(ex.ExecutorOptions("local", workers=2))
    pool.__enter__()
    try:
        yield pool
    finally:
        pool.__exit__(None, None, None)


def _on(executor, request):
    """(options, entered executor or None) for a run through the API on `executor`."""
    if executor == "serial":
        return ex.ExecutorOptions(progress=False), None
    if executor == "local":
        return ex.ExecutorOptions("local", workers=2, progress=False), request.getfixturevalue("local_pool")
    addr = request.getfixturevalue("cluster").scheduler_address
    return ex.ExecutorOptions("dask", scheduler=addr, progress=False), None


# ----------------------------------------------------------------------------------------------
# byte-identical outputs


def test_default_synth_unchanged_by_executor_layer(synth_serial, tmp_path):
    # the default (serial) command writes exactly what data.synthetic.write_dataset writes
    from cmfiou_ref.data.synthetic import write_dataset

    write_dataset(str(tmp_path), FRAMES, 3)
    assert _tree(str(tmp_path)) == _tree(synth_serial, manifests=False)


@pytest.mark.parametrize("executor", ["local", pytest.param("dask", marks=needs_dask)])
def test_synth_identical_to_serial(executor, synth_serial, tmp_path):
    out = str(tmp_path / "t")
    rc = _deadline(lambda: main(["synth", "--out", out, "--frames", str(FRAMES), "--seed", "3", "--no-progress",
                                 "--executor", executor, "--workers", "2"]))
    assert rc == 0
    assert _tree(out) == _tree(synth_serial)


def test_pseudo_local_identical_to_serial(local_pool, pseudo_serial, synth_serial, tmp_path):
    root = _copy_inputs(synth_serial, tmp_path / "t")
    ids = [f"{i:06d}" for i in range(FRAMES)]
    report = _deadline(lambda: ex.run_frames(PseudoJob(root, fmt="both"), ids, executor=local_pool,
                                             options=ex.ExecutorOptions("local", workers=2, progress=False)))
    assert report.computed == ids and report.executor == "local (2 workers)"
    assert _tree(root) == _tree(pseudo_serial)


def test_pseudo_dask_identical_to_serial(cluster, pseudo_serial, synth_serial, tmp_path, capsys):
    root = _copy_inputs(synth_serial, tmp_path / "t")
    rc = _deadline(lambda: main(["pseudo", "--data", root, "--format", "both", "--no-progress", "--executor", "dask",
                                 "--scheduler", cluster.scheduler_address, "--dashboard"]))
    assert rc == 0
    assert _tree(root) == _tree(pseudo_serial)
    assert "Dask dashboard:" in capsys.readouterr().err


# ----------------------------------------------------------------------------------------------
# killed workers, killed driver, corrupt frames


def _killed_worker_run(options, pseudo_serial, synth_serial, tmp_path):
    root = _copy_inputs(synth_serial, tmp_path / "t")
    marks = tmp_path / "marks"
    marks.mkdir()
    job = KillOnceJob(PseudoJob(root, fmt="both"), str(marks), victim="000001")
    ids = [f"{i:06d}" for i in range(FRAMES)]
    report = _deadline(lambda: ex.run_frames(job, ids, options=options), 180)
    assert (marks / "killed-000001").exists()  # the worker running 000001 really died once
    assert report.failed == {} and report.computed == ids
    assert _temporaries(root) == []  # the half-written temporary of the killed write was removed
    assert _tree(root) == _tree(pseudo_serial)


def test_local_worker_killed_midrun_still_identical(pseudo_serial, synth_serial, tmp_path):
    _killed_worker_run(ex.ExecutorOptions("local", workers=2, progress=False), pseudo_serial, synth_serial, tmp_path)


def test_dask_worker_killed_midrun_still_identical(cluster, pseudo_serial, synth_serial, tmp_path):
    _killed_worker_run(ex.ExecutorOptions("dask", scheduler=cluster.scheduler_address, progress=False),
                       pseudo_serial, synth_serial, tmp_path)


def test_local_frame_that_always_kills_its_worker_is_reported(tmp_path, monkeypatch):
    # a frame that kills every worker it runs on: reported by id after MAX_CRASHES, the others complete.
    # One worker and MAX_CRASHES 2 (3 by default) keep the pool restarts to two; the loss of two frames
    # in flight at once (no count, both rerun alone) is what the kill-once test above usually meets.
    monkeypatch.setattr(ex, "MAX_CRASHES", 2)
    root = str(tmp_path)
    ids = _toy_tree(root, 4)

    job = KillAlwaysJob(ToyJob(root), "000002")
    report = _deadline(lambda: ex.run_frames(job, ids, options=ex.ExecutorOptions("local", workers=1, progress=False)),
                       180)
    assert list(report.failed) == ["000002"] and "died 2 times" in report.failed["000002"]
    assert report.computed == ["000000", "000001", "000003"] and report.exit_status == 1


@dataclass(frozen=True)
class KillAlwaysJob(_Wrapping):
    """Wraps a job: frame `victim` SIGKILLs the process running it, every time."""

    inner: object
    victim: str

    def __call__(self, fid):
        if fid == self.victim:
            os.kill(os.getpid(), signal.SIGKILL)
        return self.inner(fid)


def test_killed_driver_resumes_skipping_finished_frames(pseudo_serial, synth_serial, tmp_path):
    root = _copy_inputs(synth_serial, tmp_path / "t")
    manifest = os.path.join(root, ex.MANIFEST_DIR, "pseudo-training-both.jsonl")
    cmd = [sys.executable, "-m", "cmfiou_ref.cli", "pseudo", "--data", root, "--format", "both", "--no-progress"]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    try:
        t0 = time.monotonic()
        while time.monotonic() - t0 < 120:
            if os.path.exists(manifest) and len(_manifest_records(manifest)) >= 2:
                break
            if proc.poll() is not None:
                break
            time.sleep(0.01)
        os.killpg(proc.pid, signal.SIGKILL)  # the driver's own process group (start_new_session)
    finally:
        proc.wait(timeout=60)
    done = [r["frame"] for r in _manifest_records(manifest)]
    assert 2 <= len(done) < FRAMES, done  # killed mid-run, some frames finished
    inodes = {rel: os.stat(os.path.join(root, rel)).st_ino
              for r in _manifest_records(manifest) for rel in r["outputs"]}
    rc = _deadline(lambda: main(["pseudo", "--data", root, "--format", "both", "--no-progress"]))
    assert rc == 0
    # finished frames were skipped: their files are the very same inodes (a rewrite renames a new file)
    assert {rel: os.stat(os.path.join(root, rel)).st_ino for rel in inodes} == inodes
    assert _temporaries(root) == []
    assert _tree(root) == _tree(pseudo_serial)
    assert sorted(r["frame"] for r in _manifest_records(manifest)) == [f"{i:06d}" for i in range(FRAMES)]


def _truncate_scan(root, fid):
    with open(os.path.join(root, "training", "velodyne", f"{fid}.bin"), "r+b") as f:
        f.truncate(1000)  # not a multiple of 16 bytes: a truncated scan


def _check_all_but_corrupt(root, pseudo_serial, fid):
    got, want = _tree(root, manifests=False), _tree(pseudo_serial, manifests=False)
    for rel, data in want.items():
        if fid in rel and ("velodyne_depth" in rel or "pseudo" in rel):
            assert rel not in got  # the failed frame wrote nothing
        elif rel != os.path.join("training", "velodyne", f"{fid}.bin"):
            assert got[rel] == data, rel


def test_corrupt_frame_cli_reports_id_and_exit_status(pseudo_serial, synth_serial, tmp_path, capsys):
    root = _copy_inputs(synth_serial, tmp_path / "t")
    _truncate_scan(root, "000001")
    rc = main(["pseudo", "--data", root, "--format", "both", "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 1
    assert "frame 000001 failed: KittiFormatError:" in err and "000001.bin" in err and "multiple of 16" in err
    _check_all_but_corrupt(root, pseudo_serial, "000001")


@pytest.mark.parametrize("executor", ["local", pytest.param("dask", marks=needs_dask)])
def test_corrupt_frame_reported_others_complete(executor, request, pseudo_serial, synth_serial, tmp_path):
    root = _copy_inputs(synth_serial, tmp_path / "t")
    _truncate_scan(root, "000001")
    options, pool = _on(executor, request)
    ids = [f"{i:06d}" for i in range(FRAMES)]
    notes = []
    report = _deadline(lambda: ex.run_frames(PseudoJob(root, fmt="both"), ids, options=options, executor=pool,
                                             log=notes.append))
    assert list(report.failed) == ["000001"] and report.exit_status == 1
    assert report.failed["000001"].startswith("KittiFormatError: ") and "multiple of 16" in report.failed["000001"]
    assert report.computed == ["000000", "000002"]
    assert any(n.startswith("frame 000001 failed: KittiFormatError") for n in notes)
    _check_all_but_corrupt(root, pseudo_serial, "000001")


# ----------------------------------------------------------------------------------------------
# the manifest, on the toy job (cheap)


def test_rerun_skips_verified_frames_and_redoes_changed_ones(tmp_path):
    root = str(tmp_path)
    ids = _toy_tree(root)
    opts = ex.ExecutorOptions(progress=False)
    first = ex.run_frames(ToyJob(root), ids, options=opts)
    assert first.computed == ids and first.skipped == [] and first.stats("n") == [0, 1, 2, 3, 4]
    assert sorted(first.cpu_seconds) == ids and min(first.cpu_seconds.values()) >= 0
    manifest = os.path.join(root, ex.MANIFEST_DIR, "toy.jsonl")
    manifest_bytes = open(manifest, "rb").read()
    ref = _tree(root, manifests=False)
    # an output changed on disk (same size), an output deleted, an input changed: those three rerun
    out1 = os.path.join(root, "out", "000001.txt")
    data = open(out1, "rb").read()
    open(out1, "wb").write(data[:-2] + b"X\n")
    os.unlink(os.path.join(root, "out", "000003.txt"))
    atomic_write_text(os.path.join(root, "in", "000004.txt"), "frame 000004\n")  # same bytes: still skipped
    atomic_write_text(os.path.join(root, "in", "000000.txt"), "frame 0 changed\n")
    again = ex.run_frames(ToyJob(root), ids, options=opts)
    assert again.computed == ["000000", "000001", "000003"] and again.skipped == ["000002", "000004"]
    now = _tree(root, manifests=False)
    assert {k: v for k, v in now.items() if "000000" not in k} == {k: v for k, v in ref.items() if "000000" not in k}
    assert again.stats("n") == [0, 1, 2, 3, 4]  # skipped frames report their recorded stats, in frame order
    forced = ex.run_frames(ToyJob(root), ids, options=ex.ExecutorOptions(force=True, progress=False))
    assert forced.computed == ids
    atomic_write_text(os.path.join(root, "in", "000000.txt"), "frame 000000\n")
    ex.run_frames(ToyJob(root), ids, options=ex.ExecutorOptions(force=True, progress=False))
    assert open(manifest, "rb").read() == manifest_bytes  # the manifest itself is deterministic (no timings)


def test_manifest_other_params_start_fresh(tmp_path):
    root = str(tmp_path)
    ids = _toy_tree(root, 2)
    opts = ex.ExecutorOptions(progress=False)
    ex.run_frames(ToyJob(root, seed=0), ids, options=opts)
    notes = []
    r = ex.run_frames(ToyJob(root, seed=1), ids, options=opts, log=notes.append)
    assert r.computed == ids and any("other parameters" in n for n in notes)
    assert ex.run_frames(ToyJob(root, seed=1), ids, options=opts).skipped == ids


def test_manifest_torn_last_line_is_dropped(tmp_path):
    root = str(tmp_path)
    ids = _toy_tree(root, 3)
    opts = ex.ExecutorOptions(progress=False)
    ex.run_frames(ToyJob(root), ids[:2], options=opts)
    path = os.path.join(root, ex.MANIFEST_DIR, "toy.jsonl")
    with open(path, "ab") as f:
        f.write(b'{"frame": "000002", "outp')  # a driver killed in the middle of an append
    r = ex.run_frames(ToyJob(root), ids, options=opts)
    assert r.skipped == ids[:2] and r.computed == ids[2:]
    assert [x["frame"] for x in _manifest_records(path)] == ids  # rewritten whole, then appended


def test_manifest_garbage_line_named(tmp_path):
    root = str(tmp_path)
    ids = _toy_tree(root, 2)
    ex.run_frames(ToyJob(root), ids, options=ex.ExecutorOptions(progress=False))
    path = os.path.join(root, ex.MANIFEST_DIR, "toy.jsonl")
    lines = open(path).read().splitlines()
    open(path, "w").write("\n".join([lines[0], "not json", *lines[1:]]) + "\n")
    with pytest.raises(ex.InputError, match=r"toy\.jsonl:2: not a manifest record"):
        ex.run_frames(ToyJob(root), ids, options=ex.ExecutorOptions(progress=False))


def test_toy_failure_reported_and_identical_on_local_pool(local_pool, tmp_path):
    a, b = str(tmp_path / "a"), str(tmp_path / "b")
    ids = _toy_tree(a, 6)
    _toy_tree(b, 6)
    for root in (a, b):
        atomic_write_text(os.path.join(root, "in", "000004.txt"), "corrupt\n")
    ra = ex.run_frames(ToyJob(a), ids, options=ex.ExecutorOptions(progress=False))
    rb = _deadline(lambda: ex.run_frames(ToyJob(b), ids, executor=local_pool,
                                         options=ex.ExecutorOptions("local", workers=2, progress=False)))
    assert ra.failed == rb.failed == {"000004": "ValueError: in/000004.txt: corrupt input"}
    assert ra.exit_status == rb.exit_status == 1
    assert _tree(a) == _tree(b)


# ----------------------------------------------------------------------------------------------
# options and the optional extra


def test_dask_missing_names_the_extra(tmp_path):
    # in a subprocess: hiding `distributed` here would pull it from under this module's running cluster
    code = ("import sys; sys.modules['distributed'] = None\n"  # `import distributed` -> ImportError
            "from cmfiou_ref import executor as ex\n"
            "try:\n    ex.import_distributed()\nexcept ex.ExtraMissingError as e:\n    print('raised:', e)\n"
            "from cmfiou_ref.cli import main\n"
            f"sys.exit(main(['synth', '--out', {str(tmp_path)!r}, '--frames', '1', '--executor', 'dask', "
            "'--no-progress']))\n")
    p = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stderr
    assert "raised: --executor dask needs the optional extra [dask]" in p.stdout
    assert "pip install 'cmfiou-ref[dask]'" in p.stderr


@pytest.mark.parametrize("argv, needle", [
    (["--executor", "local", "--scheduler", "tcp://127.0.0.1:1"], "--scheduler"),
    (["--workers", "2"], "--workers"),
    (["--executor", "local", "--workers", "0"], "--workers"),
    (["--executor", "local", "--dashboard"], "--dashboard"),
    (["--executor", "dask", "--workers", "2", "--scheduler", "tcp://127.0.0.1:1"], "--scheduler and --workers"),
])
def test_bad_executor_flags_named(argv, needle, tmp_path, capsys):
    assert main(["synth", "--out", str(tmp_path), "--frames", "1", "--no-progress"] + argv) == 2
    assert needle in capsys.readouterr().err
