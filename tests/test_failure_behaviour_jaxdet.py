"""Issue #35, the detector's rows: what a crash, a Ctrl-C, a damaged file or impossible input does to jaxdet.

The training rows run in one real subprocess (``DRIVER``): it calls ``jaxdet.cli.main`` for each command the
test sends, so the train step compiles once for the whole file, while the signals are real OS signals sent
by this process to that one at chosen moments of a run, as a user's Ctrl-C or a scheduler's SIGTERM. The
independent reference is an uninterrupted run that checkpoints every step: an interrupted run's checkpoint N
must hold bitwise the reference's state N (their SHA-256 digests, recorded with every array, are equal), and
every resumed chain must end in bitwise the reference's weights.
"""
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from test_train import TINY, make_shapes

# one worker: the driver subprocess and its reference run (a cold compile), once
pytestmark = pytest.mark.xdist_group("failure_behaviour_jaxdet")

STEPS = 24
TRAIN_SET = ["lr=0.01", "batch_size=2", "log_every=1", f"steps={STEPS}"]

DRIVER = textwrap.dedent("""
    import contextlib, io, json, signal, sys, warnings
    from jaxdet.cli import main
    for s in (signal.SIGINT, signal.SIGTERM):   # idle between runs: a late signal must not kill the driver
        signal.signal(s, signal.SIG_IGN)
    print(json.dumps({"ready": True}), flush=True)
    for line in sys.stdin:
        out, err = io.StringIO(), io.StringIO()
        with warnings.catch_warnings(record=True) as w, contextlib.redirect_stdout(out), \\
                contextlib.redirect_stderr(err):
            warnings.simplefilter("always")
            print("started", file=sys.__stdout__, flush=True)
            rc = main(json.loads(line))
        print(json.dumps({"rc": rc, "out": out.getvalue(), "err": err.getvalue(),
                          "warnings": [str(x.message) for x in w]}), flush=True)
""")


class Driver:
    """The subprocess running ``jaxdet.cli.main`` per command; ``run(argv, on_start)`` calls ``on_start(self)``
    once the command has started (to send signals), and returns its result dict."""

    def __init__(self, tmp):
        env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=os.pathsep.join(
            [os.path.dirname(os.path.dirname(os.path.abspath(__file__)))] + sys.path))
        self.p = subprocess.Popen([sys.executable, "-c", DRIVER], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                  text=True, env=env, cwd=tmp)
        assert json.loads(self.p.stdout.readline())["ready"]

    def run(self, argv, on_start=None):
        self.p.stdin.write(json.dumps(argv) + "\n")
        self.p.stdin.flush()
        assert self.p.stdout.readline().strip() == "started"
        if on_start is not None:
            on_start(self)
        line = self.p.stdout.readline()
        assert line, "driver died"
        return json.loads(line)

    def kill(self, sig):
        os.kill(self.p.pid, sig)

    def close(self):
        self.p.stdin.close()
        self.p.wait(timeout=60)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("fb")
    return make_shapes(str(root / "train"), 8, 5), root


@pytest.fixture(scope="module")
def driver(data):
    d = Driver(str(data[1]))
    yield d
    d.close()


def train_argv(data, workdir, *sets):
    (ann, images), _ = data
    return ["train", "--preset", "tiny", "--train", ann, "--images-root", images, "--workdir", str(workdir),
            "--set", *TINY, *TRAIN_SET, *sets]


def log_lines(workdir):
    try:
        with open(os.path.join(workdir, "train_log.jsonl")) as f:
            return sum(1 for _ in f)
    except FileNotFoundError:
        return 0


def when_logged(workdir, n, *sigs, gap=0.0):
    """on_start callback: once the run has logged ``n`` steps in all (train_log.jsonl), send ``sigs``."""
    def go(drv):
        t0 = time.time()
        while log_lines(workdir) < n:
            assert time.time() - t0 < 120, "run did not reach the step"
            time.sleep(0.002)
        for s in sigs:
            drv.kill(s)
            time.sleep(gap)
    return go


def when_exists(path, sig):
    """on_start callback: send ``sig`` once ``path`` exists (train() writes train_config.json after it took the
    lock and its signal handlers, before the first step)."""
    def go(drv):
        t0 = time.time()
        while not os.path.exists(path):
            assert time.time() - t0 < 120, f"{path} never appeared"
            time.sleep(0.002)
        drv.kill(sig)
    return go


def ckpt_steps(workdir):
    d = os.path.join(workdir, "checkpoints")
    return sorted(int(p) for p in os.listdir(d) if p.isdigit()) if os.path.isdir(d) else []


def ckpt_digests(workdir, step):
    with open(os.path.join(workdir, "checkpoints", str(step), "meta", "metadata")) as f:
        return json.load(f)["sha256"]


def model_digests(model_dir):
    with open(os.path.join(model_dir, "meta.json")) as f:
        return json.load(f)["params_sha256"]


@pytest.fixture(scope="module")
def reference(data, driver):
    """The uninterrupted run: a checkpoint after every step (the states an interrupt may name), the exported
    model at the end. While it runs, a second `python -m jaxdet train` into the same workdir is refused."""
    wd = data[1] / "ref"
    second = {}

    def contend(drv):
        while not os.path.exists(wd / "run.lock"):
            time.sleep(0.01)
        env = dict(os.environ, JAX_PLATFORMS="cpu")
        second["proc"] = subprocess.run([sys.executable, "-m", "jaxdet", *train_argv(data, wd)], env=env,
                                        capture_output=True, text=True, timeout=300)

    res = driver.run(train_argv(data, wd, "checkpoint_every=1", f"keep_checkpoints={STEPS + 1}"), contend)
    assert res["rc"] == 0, res
    assert ckpt_steps(wd) == list(range(1, STEPS + 1))
    return wd, second["proc"]


def test_a_second_run_on_a_busy_workdir_is_refused(reference):
    """Row: two `jaxdet train` into one workdir at once both exited 0, model/ held the other run's weights."""
    wd, second = reference
    assert second.returncode == 2, second.stderr[-2000:]
    assert "in use by another training run" in second.stderr and f"on {socket.gethostname()}" in second.stderr
    assert not os.path.exists(wd / "run.lock")  # released by the run that held it


def test_interrupts_at_any_moment_resume_bitwise(data, driver, reference):
    """Row: Ctrl-C during training checkpointed step 17's state as 16 (or failed). Now SIGINT / SIGTERM at
    several moments of one chain of runs: at startup (nothing written), mid-run (the checkpoint named N holds
    the reference's state N exactly), twice in a row (stopped at once, the last checkpoint intact), a dead
    run's stale lock (taken over with a warning); the chain ends in the reference's weights, bit for bit."""
    ref, _ = reference
    wd = data[1] / "chain"
    argv = train_argv(data, wd, "checkpoint_every=5")

    r = driver.run(argv, when_exists(wd / "train_config.json", signal.SIGINT))  # in the run's startup
    assert r["rc"] == 130 and "nothing" in r["err"], r
    assert ckpt_steps(wd) == []

    for sig, rc, at in ((signal.SIGINT, 130, 3), (signal.SIGTERM, 143, 9)):
        r = driver.run(argv, when_logged(wd, at, sig))
        assert r["rc"] == rc, (r, open(wd / "train_log.jsonl").read())
        n = ckpt_steps(wd)[-1]
        assert f"stopped after step {n}" in r["err"] and "holds its state" in r["err"], r
        assert n >= at and ckpt_digests(wd, n) == ckpt_digests(ref, n), (sig, n, r, open(wd / "train_log.jsonl").read())

    before = ckpt_steps(wd)[-1]
    r = driver.run(argv, when_logged(wd, log_lines(wd) + 2, signal.SIGINT, signal.SIGINT))
    assert r["rc"] == 130, r
    assert ckpt_steps(wd)[-1] >= before
    for n in ckpt_steps(wd):                                        # whatever was written is the reference's
        assert ckpt_digests(wd, n) == ckpt_digests(ref, n), n

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (wd / "run.lock").write_text(json.dumps({"pid": dead.pid, "host": socket.gethostname(), "started": 0}))
    r = driver.run(argv)
    assert r["rc"] == 0, r
    assert any("taking over a stale lock" in w for w in r["warnings"]), r
    assert model_digests(wd / "model") == model_digests(ref / "model")
    a, b = _weights(wd / "model"), _weights(ref / "model")
    assert len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b))


def _weights(model_dir):
    import jax
    from flax import nnx

    from jaxdet.checkpoint import _WEIGHTS, load_model

    model, _ = load_model(model_dir)
    return [np.asarray(x) for x in jax.tree.leaves(nnx.state(model, _WEIGHTS))]


def _copy_run(ref, dst, last):
    """A workdir holding the reference's train config and its checkpoints up to step ``last`` (the last 3)."""
    os.makedirs(dst / "checkpoints")
    shutil.copy(ref / "train_config.json", dst / "train_config.json")
    for s in range(last - 2, last + 1):
        shutil.copytree(ref / "checkpoints" / str(s), dst / "checkpoints" / str(s))


def _biggest_file(d):
    files = [os.path.join(r, f) for r, _, fs in os.walk(d) for f in fs]
    return max(files, key=os.path.getsize)


def test_damaged_latest_checkpoint_falls_back_to_the_newest_intact(data, driver, reference):
    """Rows: a checkpoint cut short stopped the rerun with a JSON/orbax error; a bit-flipped one resumed into
    NaN. Now each is reported by name, set aside, and the run resumes from the one before, to the reference's
    final weights."""
    ref, _ = reference
    for kind in ("truncated", "bitflip"):
        wd = data[1] / f"dmg-{kind}"
        _copy_run(ref, wd, 20)
        if kind == "truncated":   # a crash mid-write: the meta JSON cut in half
            p = wd / "checkpoints" / "20" / "meta" / "metadata"
            p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
        else:                     # one flipped bit in the middle of the biggest array file
            p = _biggest_file(wd / "checkpoints" / "20" / "state")
            raw = bytearray(open(p, "rb").read())
            raw[len(raw) // 2] ^= 0x10
            open(p, "wb").write(bytes(raw))
        r = driver.run(train_argv(data, wd, "checkpoint_every=5"))
        assert r["rc"] == 0, r
        assert f"checkpoint {wd / 'checkpoints' / '20'}" in r["out"] and "resuming from step 19" in r["out"], r
        assert os.listdir(wd / "checkpoints.damaged")[0].startswith("20-")
        assert model_digests(wd / "model") == model_digests(ref / "model"), kind


def test_checkpoint_digests_catch_altered_values_and_nan_after_resume_names_the_checkpoint(data, driver,
                                                                                              reference, tmp_path):
    """A checkpoint whose orbax files are well formed but whose values changed fails its digests; one written
    with valid digests whose state diverges at the first step (here: a head weight of 3e38) stops with a
    message naming that checkpoint, not the learning rate."""
    import jax.numpy as jnp

    from jaxdet.train_checkpoints import CheckpointDamaged, TrainCheckpoints

    ref, _ = reference
    src = TrainCheckpoints(ref / "checkpoints", 100)
    flat = src.mngr.restore(20, args=src.ocp.args.Composite(state=src.ocp.args.StandardRestore()))["state"]
    meta = src.mngr.restore(20, args=src.ocp.args.Composite(meta=src.ocp.args.JsonRestore()))["meta"]
    src.close()
    leaves = [jnp.asarray(flat[f"l{i:05d}"]) for i in range(len(flat))]
    k = next(i for i, p in enumerate(meta["leaf_paths"]) if "cls" in p and "kernel" in p)

    # altered after writing: the recorded digests no longer match
    wd = tmp_path / "alt"
    ck = TrainCheckpoints(wd / "checkpoints", 3)
    ck.save(20, leaves, {k_: v for k_, v in meta.items() if k_ not in ("leaf_paths", "sha256", "step")})
    ck.wait()
    mp = wd / "checkpoints" / "20" / "meta" / "metadata"
    m = json.loads(mp.read_text())
    m["sha256"][k] = "0" * 32
    mp.write_text(json.dumps(m))
    ck.mngr.reload()
    with pytest.raises(CheckpointDamaged, match="differ from the digests"):
        ck.restore(20, leaves, None)
    ck.close()

    # well formed, finite, digests valid, but diverging at once
    wd = tmp_path / "nan"
    os.makedirs(wd)
    shutil.copy(ref / "train_config.json", wd / "train_config.json")
    bad = list(leaves)
    bad[k] = jnp.full_like(leaves[k], 3e38)
    ck = TrainCheckpoints(wd / "checkpoints", 3)
    ck.save(20, bad, {k_: v for k_, v in meta.items() if k_ not in ("leaf_paths", "sha256", "step")})
    ck.close()
    # leaf paths as the train loop writes them: the template's, which this flat list lacks
    m = json.loads((wd / "checkpoints" / "20" / "meta" / "metadata").read_text())
    m["leaf_paths"] = meta["leaf_paths"]
    (wd / "checkpoints" / "20" / "meta" / "metadata").write_text(json.dumps(m))
    r = driver.run(train_argv(data, wd, "checkpoint_every=5"))
    assert r["rc"] == 3, r
    assert "the first step after resuming from checkpoint" in r["err"] and str(wd / "checkpoints" / "20") in r["err"]
    assert "suspect the checkpoint" in r["err"], r


# -- exported models ----------------------------------------------------------------------------------

def _edit_meta(model_dir, dst, edit):
    shutil.copytree(model_dir, dst)
    m = json.loads((dst / "meta.json").read_text())
    edit(m)
    (dst / "meta.json").write_text(json.dumps(m))
    return dst


def test_exported_model_is_checked_against_its_meta_and_checksums(reference, tmp_path):
    """Rows: a bit-flipped `params` detected nothing (weights up to 2.4e37); meta.json with 7 classes or another
    width gave a TypeError at the first detect; meta.json without class_names a KeyError. Each is now the
    ValueError load_model's docstring promises, at load time, naming what is wrong."""
    from jaxdet.checkpoint import load_model

    model_dir = reference[0] / "model"
    load_model(model_dir)                                    # the intact export loads
    flipped = tmp_path / "flip"
    shutil.copytree(model_dir, flipped)
    p = _biggest_file(flipped / "params")
    raw = bytearray(open(p, "rb").read())
    raw[len(raw) // 2] ^= 0x40
    open(p, "wb").write(bytes(raw))
    with pytest.raises(ValueError, match="differ from the checksums in meta.json|unreadable"):
        load_model(flipped)

    def seven(m):
        m["num_classes"] = 7
        m["class_names"] = [f"c{i}" for i in range(7)]

    with pytest.raises(ValueError, match=r"does not describe the stored weights.*the model needs \(8,\)"):
        load_model(_edit_meta(model_dir, tmp_path / "seven", seven))
    with pytest.raises(ValueError, match="does not describe the stored weights"):
        load_model(_edit_meta(model_dir, tmp_path / "wide", lambda m: m["config"].update(width=0.25)))
    with pytest.raises(ValueError, match="'class_names' must be a list of 2"):
        load_model(_edit_meta(model_dir, tmp_path / "nonames", lambda m: m.pop("class_names")))
    with pytest.raises(ValueError, match="3 class names"):
        load_model(_edit_meta(model_dir, tmp_path / "three", lambda m: m.update(class_names=["a", "b", "c"])))
    with pytest.raises(ValueError, match="params_sha256"):
        load_model(_edit_meta(model_dir, tmp_path / "nosum", lambda m: m.pop("params_sha256")))


# -- inputs -------------------------------------------------------------------------------------------

def test_truncated_image_is_an_error_naming_the_file_or_skipped_by_flag(data, reference, tmp_path, capsys):
    """Row: a truncated JPEG passed to `jaxdet detect` warned from libjpeg, exited 0 and detected on a half-grey
    image. Now loading it raises naming the file (detect exits 2 before any work); ``--skip-unreadable`` skips
    it with a count. A PNG cut short is caught the same way; a complete JPEG with bytes after its end loads."""
    import cv2

    from jaxdet.cli import _read_images, main
    from jaxdet.data.loader import load_image

    img = cv2.imread(os.path.join(data[0][1], "0.png"))
    ok, buf = cv2.imencode(".jpg", img)
    full = buf.tobytes()
    good, cut, tail = tmp_path / "good.jpg", tmp_path / "cut.jpg", tmp_path / "tail.jpg"
    good.write_bytes(full)
    cut.write_bytes(full[: len(full) * 2 // 3])
    tail.write_bytes(full + b"appended-video-data")
    # independent check that this is the reported case: OpenCV itself returns an image for the cut file
    assert cv2.imread(str(cut)) is not None
    np.testing.assert_array_equal(load_image(str(tail)), load_image(str(good)))
    with pytest.raises(ValueError, match=f"{cut}.*truncated"):
        load_image(str(cut))
    ok, png = cv2.imencode(".png", img)
    (tmp_path / "cut.png").write_bytes(png.tobytes()[:-20])
    with pytest.raises(ValueError, match="cut.png"):
        load_image(str(tmp_path / "cut.png"))

    model_dir = str(reference[0] / "model")
    assert main(["detect", "--checkpoint", model_dir, str(good), str(cut), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert str(cut) in err and "truncated" in err
    assert not os.path.exists(tmp_path / "o")
    kept, images, skipped = _read_images([str(good), str(cut)], skip=True)
    assert kept == [str(good)] and len(images) == 1 and [p for p, _ in skipped] == [str(cut)]
    assert "skipped 1 of 2 images" in capsys.readouterr().err
    with pytest.raises(ValueError, match="none of the 1 images"):
        _read_images([str(cut)], skip=True)


def test_empty_or_boxless_training_set_is_an_error(data, tmp_path, capsys):
    """Row: a COCO file whose annotation list is empty trained the whole schedule on zero boxes, exit 0."""
    from jaxdet.cli import main

    (ann, images), _ = data
    coco = json.load(open(ann))
    for name, edit in (("noboxes", lambda c: c.update(annotations=[])),
                       ("noimages", lambda c: c.update(images=[], annotations=[]))):
        c = json.loads(json.dumps(coco))
        edit(c)
        path = tmp_path / f"{name}.json"
        path.write_text(json.dumps(c))
        wd = tmp_path / f"w-{name}"
        assert main(["train", "--preset", "tiny", "--train", str(path), "--images-root", images,
                     "--workdir", str(wd)]) == 2
        err = capsys.readouterr().err
        assert ("no boxes to train on" if name == "noboxes" else "has no images") in err, err
        assert not os.path.exists(wd / "checkpoints")


def test_zero_size_image_is_rejected_when_annotations_are_read(data, tmp_path):
    """Row: a COCO image with width 0 gave a ZeroDivisionError traceback."""
    from jaxdet.data.coco import load_coco
    from jaxdet.data.voc import parse_voc_xml

    (ann, images), _ = data
    coco = json.load(open(ann))
    coco["images"][3]["width"] = 0
    path = tmp_path / "w0.json"
    path.write_text(json.dumps(coco))
    with pytest.raises(ValueError, match=r"image 4 \(3.png\) has size 0 x 64"):
        load_coco(str(path), images)
    xml = tmp_path / "a.xml"
    xml.write_text("<annotation><filename>a.jpg</filename><size><width>10</width><height>0</height></size>"
                   "</annotation>")
    with pytest.raises(ValueError, match="size 10 x 0"):
        parse_voc_xml(str(xml))


# -- one run per workdir ------------------------------------------------------------------------------

def test_workdir_lock_refuses_live_owners_and_takes_over_dead_ones(tmp_path):
    from jaxdet.runguard import WorkdirInUse, WorkdirLock

    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        lock = tmp_path / "run.lock"
        lock.write_text(json.dumps({"pid": live.pid, "host": socket.gethostname(), "started": 0}))
        with pytest.raises(WorkdirInUse, match=f"pid {live.pid} on {socket.gethostname()}"):
            WorkdirLock(tmp_path).acquire()
        lock.write_text(json.dumps({"pid": 1, "host": "elsewhere.example", "started": 0}))
        with pytest.raises(WorkdirInUse, match="on host elsewhere.example.*delete the lock file"):
            WorkdirLock(tmp_path).acquire()
    finally:
        live.kill()
        live.wait()
    lock.write_text(json.dumps({"pid": live.pid, "host": socket.gethostname(), "started": 0}))
    with pytest.warns(UserWarning, match=f"stale lock .*pid {live.pid}"):
        with WorkdirLock(tmp_path):
            assert json.loads(lock.read_text())["pid"] == os.getpid()
            with pytest.raises(WorkdirInUse):          # the same process cannot train twice into it either
                WorkdirLock(tmp_path).acquire()
    assert not lock.exists()


# -- ops ----------------------------------------------------------------------------------------------

def _iou64(a, b):
    """float64 NumPy IoU (the reference)."""
    a, b = np.asarray(a, np.float64)[:, None], np.asarray(b, np.float64)[None]
    iw = np.clip(np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0]), 0, None)
    ih = np.clip(np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1]), 0, None)
    area = lambda x: (x[..., 2] - x[..., 0]) * (x[..., 3] - x[..., 1])  # noqa: E731
    inter = iw * ih
    return inter / (area(a) + area(b) - inter)


def test_iou_and_nms_hold_for_huge_coordinates():
    """Row: box coordinates >= 1e19: IoU overflowed to 0. Now equal to float64 at 1e19 and 1e35 (coordinates up to 1.6e37), and bitwise the
    plain formula below the rescaling range."""
    from jaxdet.ops.boxes import _iou_pairs, box_iou
    from jaxdet.ops.nms import nms
    from jaxdet.ops.soft_nms import soft_nms

    rng = np.random.default_rng(0)
    base = rng.uniform(0, 100, (12, 2))
    boxes = np.concatenate([base, base + rng.uniform(5, 60, (12, 2))], axis=1).astype(np.float32)
    scores = rng.uniform(0.1, 1, 12).astype(np.float32)
    for scale in (1e19, 1e35):
        big = boxes.astype(np.float64) * scale
        np.testing.assert_allclose(np.asarray(box_iou(big.astype(np.float32), big.astype(np.float32))),
                                   _iou64(big, big), rtol=2e-5, atol=1e-6)
        np.testing.assert_array_equal(np.asarray(nms(big.astype(np.float32), scores, 0.3, 12)[0]),
                                      np.asarray(nms(boxes, scores, 0.3, 12)[0]))
        np.testing.assert_array_equal(np.asarray(soft_nms(big.astype(np.float32), scores, max_output=12)[0]),
                                      np.asarray(soft_nms(boxes, scores, max_output=12)[0]))
    import jax.numpy as jnp

    np.testing.assert_array_equal(np.asarray(box_iou(boxes, boxes)),
                                  np.asarray(_iou_pairs(jnp.asarray(boxes)[:, None], jnp.asarray(boxes)[None])))


def test_gaussian_soft_nms_sigma_must_be_positive():
    """Row: gaussian soft-NMS with sigma 0 divided by zero silently. Now refused where it enters: the model
    config (and so `--set soft_nms_sigma=0` for train and eval) and soft_nms's concrete argument."""
    from jaxdet.config import ModelConfig
    from jaxdet.ops.soft_nms import batched_soft_nms, soft_nms
    from jaxdet.train_config import apply_eval_overrides, apply_overrides, default_config

    b = np.array([[0, 0, 2, 2], [1, 0, 3, 2]], np.float32)
    s = np.array([0.9, 0.8], np.float32)
    for sigma in (0.0, -0.5, float("nan")):
        with pytest.raises(ValueError, match="sigma > 0"):
            soft_nms(b, s, max_output=2, method="gaussian", sigma=sigma)
        with pytest.raises(ValueError, match="sigma > 0"):
            batched_soft_nms(b, s, np.zeros(2, np.int32), max_output=2, method="gaussian", sigma=sigma)
        with pytest.raises(ValueError, match="soft_nms_sigma"):
            ModelConfig(soft_nms_sigma=sigma)
    with pytest.raises(ValueError, match="soft_nms_sigma"):
        apply_overrides(default_config("tiny"), ["soft_nms_sigma=0"])
    with pytest.raises(ValueError, match="soft_nms_sigma"):
        apply_eval_overrides(ModelConfig(), ["soft_nms_sigma=0"])
    idx, sc, n = soft_nms(b, s, max_output=2, method="gaussian", sigma=0.5)
    np.testing.assert_allclose(np.asarray(sc), [0.9, 0.8 * np.exp(-(1 / 3) ** 2 / 0.5)], rtol=1e-6)
