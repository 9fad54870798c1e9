"""Training: a tiny detector learns simple shapes; resume repeats an uninterrupted run; divergence stops cleanly;
the train config's recipe, schedule and --set overrides; the loader's determinism."""
import dataclasses
import json
import os
import subprocess
import sys
import textwrap

import cv2
import jax
import numpy as np
import pytest

from jaxdet.data.coco import load_coco
from jaxdet.data.loader import TrainLoader
from jaxdet.train import TrainingDiverged, train
from jaxdet.train_config import apply_overrides, default_config, make_optimizer, schedule_steps

S = 64
CLASSES = ("rectangle", "disc")
# One model/target configuration for every training test in this file (and test_cli.py), so the jitted
# train step compiles once per process; steps, lr, checkpointing are run-time values.
TINY = ["batch_size=4", f"min_size={S}", f"max_size={S}", f"buckets=[[{S},{S}]]", "fusion_stride=8",
        "width=0.125", "norm=batch", "anchor_sizes=16,32,64", "roi_batch=64", "prng_impl=unsafe_rbg",
        "progress=false", "log_every=1000"]


# Every in-process training test here and in test_cli.py shares the TINY train step: one worker runs them all
# (conftest: loadgroup), so it compiles once per test session, not once per worker.
pytestmark = pytest.mark.xdist_group("tiny_detector")
# Cheaper XLA CPU compiles for the subprocesses (their one step runs in well under a second either way); the
# in-process reference steps keep the default options: equal up to float rounding (rtol 1e-5 below).
CHEAP_XLA_FLAGS = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"


def make_shapes(root, n, seed):
    """COCO-format set of big filled rectangles and discs on a noisy background (independent of experiments/)."""
    rng = np.random.default_rng(seed)
    os.makedirs(os.path.join(root, "images"), exist_ok=True)
    images, anns = [], []
    for i in range(n):
        img = cv2.GaussianBlur(rng.integers(60, 120, (S, S, 3)).astype(np.uint8), (5, 5), 0)
        for _ in range(int(rng.integers(1, 3))):
            k = int(rng.integers(0, 2))
            s = int(rng.uniform(0.2, 0.45) * S)
            x, y = int(rng.integers(0, S - s)), int(rng.integers(0, S - s))
            color = tuple(int(c) for c in rng.integers(150, 256, 3))
            if k == 0:
                cv2.rectangle(img, (x, y), (x + s - 1, y + s - 1), color, -1)
            else:
                cv2.circle(img, (x + s // 2, y + s // 2), s // 2, color, -1)
            anns.append({"id": len(anns) + 1, "image_id": i + 1, "category_id": k + 1, "bbox": [x, y, s, s],
                         "area": s * s, "iscrowd": 0})
        cv2.imwrite(os.path.join(root, "images", f"{i}.png"), img)
        images.append({"id": i + 1, "file_name": f"{i}.png", "width": S, "height": S})
    path = os.path.join(root, "ann.json")
    with open(path, "w") as f:
        json.dump({"info": {}, "images": images, "annotations": anns,
                   "categories": [{"id": 1, "name": CLASSES[0]}, {"id": 2, "name": CLASSES[1]}]}, f)
    return path, os.path.join(root, "images")


@pytest.fixture(scope="module")
def shapes(tmp_path_factory):
    root = tmp_path_factory.mktemp("shapes")
    tr = make_shapes(str(root / "train"), 64, 0)
    va = make_shapes(str(root / "val"), 16, 1)
    return load_coco(*tr), load_coco(*va), tr, va


def tiny_cfg(*extra):
    return apply_overrides(default_config("tiny"), TINY + list(extra))


@pytest.fixture(scope="module")
def one_step(shapes, tmp_path_factory):
    """The one-process, one-device reference: metrics of one step (lr 0.01) on the first global batch."""
    return train(tiny_cfg("steps=1", "lr=0.01"), shapes[0], str(tmp_path_factory.mktemp("one")),
                 log=lambda m: None)["last"]


def test_tiny_detector_learns_shapes(shapes, tmp_path):
    train_ds, val_ds, _, (val_ann, _) = shapes
    cfg = tiny_cfg("steps=200", "lr=0.03", "warmup_steps=20", "checkpoint_every=200")
    res = train(cfg, train_ds, str(tmp_path / "run"), val_ds=val_ds, val_gt=val_ann, log=lambda m: None)
    assert res["step"] == 200 and os.path.isfile(os.path.join(res["model_dir"], "meta.json"))
    ap50 = res["eval"]["coco"]["AP50"]
    # An untrained or broken detector scores ~0 here (0.002 after 20 steps); 200 steps reach about 0.6.
    assert ap50 > 0.4, res["eval"]["coco"]
    assert os.path.isfile(tmp_path / "run" / "eval.json")
    log = [json.loads(ln) for ln in open(tmp_path / "run" / "train_log.jsonl")]
    assert log[-1]["step"] == 200 and 0 <= log[-1]["data_share"] <= 1


def _params(res):
    from flax import nnx

    return [np.asarray(x) for x in jax.tree.leaves(nnx.state(res["model"], nnx.Any(nnx.Param, nnx.BatchStat)))]


def test_resume_equals_uninterrupted(shapes, tmp_path):
    train_ds = shapes[0]
    cfg = tiny_cfg("steps=12", "lr=0.01", "checkpoint_every=5", "keep_checkpoints=2")
    ref = train(cfg, train_ds, str(tmp_path / "a"), log=lambda m: None)
    msgs = []
    first = train(apply_overrides(cfg, ["max_steps_this_run=7"]), train_ds, str(tmp_path / "b"), log=msgs.append)
    assert first["step"] == 7
    ck = tmp_path / "b" / "checkpoints"
    assert sorted(int(p) for p in os.listdir(ck) if p.isdigit()) == [5, 7]  # every 5 + at the stop, keep 2
    # a killed process loses the steps after its last checkpoint: resume from 5, not 7
    import shutil

    shutil.rmtree(ck / "7")
    second = train(cfg, train_ds, str(tmp_path / "b"), log=msgs.append)
    assert any(m.startswith("resuming from step 5") for m in msgs), msgs
    assert second["start_step"] == 5 and second["step"] == 12
    # frozen_stages was left to the run (None): resolved to 0 (no ImageNet weights), logged and recorded
    assert "frozen_stages=0: every layer trains (no ImageNet weights)" in msgs
    assert "frozen_stages=0: as when this run started" in msgs
    assert json.load(open(tmp_path / "b" / "train_config.json"))["model"]["frozen_stages"] == 0
    for a, b in zip(_params(ref), _params(second)):
        np.testing.assert_array_equal(a, b)
    assert ref["last"]["loss"] == second["last"]["loss"]


def test_init_weights_starts_a_run_from_an_exported_model(shapes, tmp_path):
    """Fine-tuning: ``init_weights`` copies every weight of an exported model (exactly) into a freshly
    initialised one; other classes or another architecture are refused with the reason."""
    from dataclasses import replace

    from jaxdet.train import init_from_model, init_model

    train_ds = shapes[0]
    # The same seed as the source run (a seed is compiled into the train step: another one costs a compile);
    # the source was trained 3 steps, so a fresh model differs from it.
    src = train(tiny_cfg("steps=3", "lr=0.01"), train_ds, str(tmp_path / "src"), log=lambda m: None)
    cfg = tiny_cfg("steps=1", "lr=0.01")
    fresh = init_model(cfg.model, train_ds.num_classes, cfg.seed)
    n = init_from_model(fresh, src["model_dir"], train_ds.class_names)
    a, b = _params({"model": fresh}), _params(src)
    untouched = _params({"model": init_model(cfg.model, train_ds.num_classes, cfg.seed)})
    assert n == len(a) == len(b) and any(not np.array_equal(x, y) for x, y in zip(a, untouched))
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    msgs = []
    res = train(apply_overrides(cfg, [f"init_weights={src['model_dir']}"]), train_ds, str(tmp_path / "ft"),
                log=msgs.append)
    assert res["step"] == 1 and any(m.startswith(f"initialized {n} weight arrays") for m in msgs), msgs
    with pytest.raises(ValueError, match="classes"):
        init_from_model(init_model(cfg.model, 2, cfg.seed), src["model_dir"], ("disc", "rectangle"))
    with pytest.raises(ValueError, match="architecture"):
        init_from_model(init_model(replace(cfg.model, width=0.25), 2, cfg.seed), src["model_dir"],
                        train_ds.class_names)


def test_divergence_stops_and_keeps_last_good_checkpoint(shapes, tmp_path):
    cfg = tiny_cfg("steps=40", "lr=1e6", "checkpoint_every=1", "keep_checkpoints=50")
    with pytest.raises(TrainingDiverged) as ei:
        train(cfg, shapes[0], str(tmp_path / "nan"), log=lambda m: None)
    e = ei.value
    assert f"at step {e.step}" in str(e) and "last good checkpoint" in str(e)
    ck = tmp_path / "nan" / "checkpoints"
    steps = sorted(int(p) for p in os.listdir(ck) if p.isdigit())
    assert e.last_checkpoint == e.step - 1 and steps[-1] == e.step - 1  # nothing written at or after the bad step
    assert not os.path.exists(tmp_path / "nan" / "model")


def test_recipe_schedule_and_overrides():
    cfg = default_config()
    assert (cfg.lr, cfg.momentum, cfg.weight_decay, cfg.batch_size, cfg.epochs) == (1e-3, 0.9, 1e-4, 2, 11.0)
    assert cfg.lr_decay_epochs == (7.0, 10.0) and cfg.model.head_dropout == 0.5
    assert cfg.targets.rpn_batch == 256 and cfg.targets.roi_batch == 128
    total, miles = schedule_steps(cfg, 100)
    assert total == 1100 and miles == (700, 1000)
    c2 = apply_overrides(cfg, ["steps=2200", "lr=0.01", "width=0.5", "norm=group", "min_size=300", "max_size=500",
                               "dtype=bfloat16", "checkpoint_every=50", "epochs=11", "batch_size=8",
                               "roi_bg_iou_lo=0", "model.head_dim=1024", "buckets=[[320,512],[512,320]]"])
    assert schedule_steps(c2, 100) == (2200, (1400, 2000))  # epoch milestones scale to steps
    assert (c2.model.width, c2.model.norm, c2.model.min_size, c2.model.dtype, c2.model.head_dim) == \
        (0.5, "group", 300, "bfloat16", 1024)
    assert c2.targets.roi_bg_iou_lo == 0.0 and c2.checkpoint_every == 50 and c2.batch_size == 8
    assert c2.model.buckets == ((320, 512), (512, 320))
    tx, sched, total = make_optimizer(apply_overrides(c2, ["warmup_steps=100"]), 100)
    np.testing.assert_allclose([float(sched(s)) for s in (0, 50, 100, 1399, 1400, 2000)],
                               [1e-5, 0.01 * (1e-3 + 0.5 * (1 - 1e-3)), 0.01, 0.01, 0.001, 0.0001], rtol=1e-4)
    with pytest.raises(ValueError, match="unknown config field 'nope'"):
        apply_overrides(cfg, ["nope=1"])
    with pytest.raises(ValueError, match="cannot parse as int"):
        apply_overrides(cfg, ["steps=abc"])
    with pytest.raises(ValueError, match="norm"):
        apply_overrides(cfg, ["norm=layer"])
    with pytest.raises(ValueError, match="KEY=VALUE"):
        apply_overrides(cfg, ["steps"])


def test_frozen_stages_default_follows_the_paper_recipe():
    """frozen_stages left at None: conv1-2 frozen when the run starts from ImageNet weights (the seed's
    tf-faster-rcnn base code), every layer otherwise; an explicit value or a resumed run's value stands."""
    from jaxdet.train_config import PRETRAINED_FROZEN_STAGES, resolve_frozen_stages

    cfg = default_config()
    assert cfg.model.frozen_stages is None and PRETRAINED_FROZEN_STAGES == 2
    cases = [((), None, 0, "no ImageNet"), (("imagenet_weights=vgg16.pth",), None, 2, "ImageNet"),
             (("imagenet_weights=vgg16_bn.pth", "norm=batch"), None, 0, "BatchNorm"),
             (("imagenet_weights=vgg16.pth", "frozen_stages=0"), None, 0, "set in the config"),
             (("frozen_stages=3",), None, 3, "set in the config"),
             (("imagenet_weights=vgg16.pth",), 0, 0, "as when this run started"),
             (("frozen_stages=auto",), 4, 4, "as when this run started")]
    for extra, saved, want, why in cases:
        c = apply_overrides(cfg, list(extra))
        out, msg = resolve_frozen_stages(c, saved)
        assert out.model.frozen_stages == want and why in msg, (extra, msg)
        assert msg.startswith(f"frozen_stages={want}"), msg
        # everything else is untouched, and resolving twice changes nothing
        assert dataclasses.replace(out.model, frozen_stages=c.model.frozen_stages) == c.model
        assert resolve_frozen_stages(out)[0] == out
    assert apply_overrides(cfg, ["model.frozen_stages=2", "frozen_stages=none"]).model.frozen_stages is None
    with pytest.raises(ValueError, match="frozen_stages=6 must be None"):
        apply_overrides(cfg, ["frozen_stages=6"])
    with pytest.raises(ValueError, match="cannot parse as int"):
        apply_overrides(cfg, ["frozen_stages=two"])
    with pytest.raises(ValueError, match="needs norm 'none' or 'group'"):
        apply_overrides(cfg, ["norm=batch", "frozen_stages=2"])


def test_weight_decay_momentum_update_matches_sgd_formula():
    import jax.numpy as jnp

    cfg = apply_overrides(default_config(), ["lr=0.1"])
    tx, sched, _ = make_optimizer(cfg, 10)
    params = {"w": jnp.ones((2, 2)), "b": jnp.ones((2,))}
    grads = {"w": jnp.full((2, 2), 0.5), "b": jnp.full((2,), 0.5)}
    st = tx.init(params)
    v_w = v_b = 0.0
    w = b = 1.0
    for _ in range(3):
        d, st = tx.update(grads, st, params)
        params = jax.tree.map(lambda p, x: p - 0.1 * x, params, d)
        v_w = 0.9 * v_w + (0.5 + 1e-4 * w)   # kernels decay
        v_b = 0.9 * v_b + 0.5                # biases do not
        w, b = w - 0.1 * v_w, b - 0.1 * v_b
    np.testing.assert_allclose(np.asarray(params["w"]), w, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(params["b"]), b, rtol=1e-6)


def test_frozen_stages_are_never_updated():
    """With model.frozen_stages=2 the optimizer leaves conv1_x / conv2_x bitwise as they were, even where a
    gradient is non-zero and weight decay would move them; every other parameter follows the SGD formula."""
    from flax import nnx

    import jaxdet

    cfg = apply_overrides(default_config(), ["lr=0.1", "frozen_stages=2"])
    assert cfg.model.frozen_stages == 2
    model = jaxdet.build("tiny", 2, rngs=nnx.Rngs(jax.random.key(0, impl="unsafe_rbg")), norm="group",
                         frozen_stages=2)
    params = nnx.state(model, nnx.Param)
    tx, _, _ = make_optimizer(cfg, 10)
    grads = jax.tree.map(lambda p: np.full(p.shape, 0.5, np.float32), params)
    st = tx.init(params)
    new = params
    for _ in range(2):
        d, st = tx.update(grads, st, new)
        new = jax.tree.map(lambda p, x: p - 0.1 * x, new, d)
    frozen = {"conv1_1", "conv1_2", "conv2_1", "conv2_2"}
    layers = model.backbone.layer_names
    for name in layers:
        before = np.asarray(params["backbone"]["layers"][name]["conv"]["kernel"][...])
        after = np.asarray(new["backbone"]["layers"][name]["conv"]["kernel"][...])
        if name in frozen:
            np.testing.assert_array_equal(after, before, err_msg=name)
        else:  # two SGD-momentum steps with decay: v1 = g + wd w0, w1 = w0 - lr v1, v2 = 0.9 v1 + g + wd w1
            v1 = 0.5 + 1e-4 * before
            w1 = before - 0.1 * v1
            np.testing.assert_allclose(after, w1 - 0.1 * (0.9 * v1 + 0.5 + 1e-4 * w1), rtol=1e-5, atol=1e-7,
                                       err_msg=name)
    assert frozen < set(layers)


def test_loader_deterministic_resumable_and_padded(shapes):
    ds = shapes[0]
    mk = lambda seed: TrainLoader(ds, batch_size=4, min_size=S, max_size=S, buckets=((S, S),), max_gt=3,  # noqa: E731
                                  seed=seed, threads=2, prefetch=2)
    a = mk(0)
    assert a.steps_per_epoch == 16
    it = a.iterate(start_step=0, num_steps=20)
    seq = list(it)
    assert [b["step"] for b in seq] == list(range(20))
    epoch0 = np.concatenate([b["indices"] for b in seq[:16]])
    assert sorted(epoch0.tolist()) == list(range(64))  # every image once per epoch
    later = list(mk(0).iterate(start_step=13, num_steps=5))
    for x, y in zip(seq[13:18], later):
        for k in ("images", "gt_boxes", "gt_mask", "indices", "flips"):
            np.testing.assert_array_equal(x[k], y[k])
    assert not np.array_equal(np.concatenate([b["indices"] for b in list(mk(1).iterate(0, 16))]), epoch0)
    b = seq[0]
    assert b["images"].shape == (4, S, S, 3) and b["images"].dtype == np.uint8
    assert b["gt_boxes"].shape == (4, 3, 4) and b["gt_mask"].dtype == bool
    # boxes follow the flips: recompute one image's boxes from its record
    for j in range(4):
        rec = ds.records[b["indices"][j]]
        want = rec.boxes.copy()
        if b["flips"][j]:
            want[:, [0, 2]] = S - rec.boxes[:, [2, 0]]
        n = len(want)
        np.testing.assert_allclose(b["gt_boxes"][j, :n], want, atol=1e-4)
        assert b["gt_mask"][j].sum() == n and not b["gt_mask"][j, n:].any()
    assert 0 < np.mean(np.concatenate([x["flips"] for x in seq])) < 1


def test_batch_size_must_divide_devices(shapes, tmp_path):
    cfg = tiny_cfg("batch_size=3", "steps=1")
    devs = [jax.devices()[0], jax.devices()[0]]  # a 2-device mesh description; checked before any work
    with pytest.raises(ValueError, match="multiple of the 2 devices"):
        train(cfg, shapes[0], str(tmp_path / "x"), devices=devs, log=lambda m: None)


def test_two_device_mesh_matches_one_device(shapes, one_step, tmp_path):
    """The same step on a 2-device CPU mesh (batch sharded, params replicated, BatchNorm statistics over the
    global batch) gives the one-device loss and gradient norm up to float reduction order."""
    tr_ann, tr_img = shapes[2]
    script = textwrap.dedent(f"""
        import json, sys
        import jax
        assert len(jax.devices()) == 2, jax.devices()
        from jaxdet.data.coco import load_coco
        from jaxdet.train import train
        from jaxdet.train_config import apply_overrides, default_config
        cfg = apply_overrides(default_config("tiny"), {TINY!r} + ["steps=1", "lr=0.01"])
        r = train(cfg, load_coco({tr_ann!r}, {tr_img!r}), sys.argv[1], log=lambda m: None)
        print(json.dumps({{"devices": r["devices"], "last": r["last"]}}))
    """)
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2 " + CHEAP_XLA_FLAGS,
               JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", script, str(tmp_path / "two")], env=env, capture_output=True,
                         text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    two = json.loads(out.stdout.strip().splitlines()[-1])
    assert len(two["devices"]) == 2
    one = one_step
    for k in ("loss", "rpn_cls", "rpn_reg", "head_cls", "head_reg", "rpn_pos", "roi_fg"):
        np.testing.assert_allclose(two["last"][k], one[k], rtol=1e-5, err_msg=k)
    np.testing.assert_allclose(two["last"]["grad_norm"], one["grad_norm"], rtol=1e-4)


def test_uint8_path_normalized_on_device_equals_resize_to_bucket():
    from jaxdet.data import transforms
    from jaxdet.data.loader import normalize_on_device, resize_pad_uint8

    rng = np.random.default_rng(0)
    buckets = ((96, 128), (128, 96), (96, 96))
    ims = [rng.integers(0, 256, (45, 70, 3), dtype=np.uint8), rng.integers(0, 256, (80, 50, 3), dtype=np.uint8)]
    for im in ims:
        want, scale, hw = transforms.resize_to_bucket(im, 96, 128, buckets)
        got, scale2, hw2 = resize_pad_uint8(im, 96, 128, buckets)
        assert got.dtype == np.uint8 and got.shape == want.shape[:2] + (3,) and (scale, hw) == (scale2, hw2)
        norm = np.asarray(jax.jit(normalize_on_device)(got[None], np.float32([hw])))[0]
        np.testing.assert_allclose(norm, want, atol=1e-5)


# -- several processes (jax.distributed) ---------------------------------------------------------------------

def test_loader_process_shards_make_the_global_batch(shapes):
    ds = shapes[0]
    mk = lambda **kw: TrainLoader(ds, batch_size=4, min_size=S, max_size=S, buckets=((S, S),), max_gt=3,  # noqa: E731
                                  seed=5, threads=2, prefetch=2, **kw)
    full = list(mk().iterate(start_step=3, num_steps=3))
    parts = [list(mk(process_index=p, process_count=2).iterate(start_step=3, num_steps=3)) for p in (0, 1)]
    assert mk(process_index=1, process_count=2).steps_per_epoch == mk().steps_per_epoch  # steps stay global
    for g, a, b in zip(full, *parts):
        assert a["images"].shape[0] == 2 and a["step"] == g["step"]
        for k in ("images", "image_hw", "gt_boxes", "gt_labels", "gt_mask", "indices", "flips"):
            np.testing.assert_array_equal(np.concatenate([a[k], b[k]]), g[k], err_msg=k)
    with pytest.raises(ValueError, match="multiple of the 3 processes"):
        mk(process_index=0, process_count=3)
    with pytest.raises(ValueError, match="process_index"):
        mk(process_index=2, process_count=2)


def test_distributed_flags_are_checked_before_jax_starts(shapes, tmp_path, capsys, monkeypatch):
    import argparse

    from jaxdet.cli import distributed_args, main

    for k in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"):
        monkeypatch.delenv(k, raising=False)
    ns = lambda **kw: argparse.Namespace(**{"coordinator": None, "num_processes": None, "process_id": None,  # noqa: E731
                                            "distributed": False, **kw})
    assert distributed_args(ns()) is None                      # the single-process path: no initialize
    kw = distributed_args(ns(coordinator="10.0.0.1:1234", num_processes=2, process_id=1))
    assert (kw["coordinator_address"], kw["num_processes"], kw["process_id"]) == ("10.0.0.1:1234", 2, 1)
    monkeypatch.setenv("JAX_NUM_PROCESSES", "4")
    monkeypatch.setenv("JAX_PROCESS_ID", "3")
    assert distributed_args(ns(coordinator="h:9")) ["num_processes"] == 4
    assert distributed_args(ns(distributed=True)) == {"num_processes": 4, "process_id": 3,
                                                      "shutdown_timeout_seconds": 3600}
    monkeypatch.delenv("JAX_NUM_PROCESSES")
    monkeypatch.delenv("JAX_PROCESS_ID")
    tr_ann, tr_img = shapes[2]
    base = ["train", "--preset", "tiny", "--train", tr_ann, "--images-root", tr_img, "--workdir", str(tmp_path)]
    for extra, msg in ((["--coordinator", "h:1", "--num-processes", "2", "--process-id", "2"], "process-id"),
                       (["--coordinator", "nohost", "--num-processes", "2", "--process-id", "0"], "HOST:PORT"),
                       (["--num-processes", "2", "--process-id", "0"], "missing --coordinator"),
                       (["--coordinator", "h:1", "--num-processes", "0", "--process-id", "0"], "num-processes")):
        assert main(base + extra) == 2, extra
        assert msg in capsys.readouterr().err, extra
    assert not os.listdir(tmp_path)                            # nothing started


def _free_port():
    import socket

    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def test_two_processes_match_one_device(shapes, one_step, tmp_path):
    """`python -m jaxdet train --coordinator ... --num-processes 2 --process-id i` in two CPU processes (one
    device each, jax.distributed on localhost, gloo collectives): each loads half of the global batch of 4,
    and the step equals the one-process, one-device step on the same global batch. Process 0 alone writes the
    log, the summary and the exported model; the orbax checkpoint is written once."""
    tr_ann, tr_img = shapes[2]
    work = str(tmp_path / "dist")
    port = _free_port()
    # cheaper XLA CPU compiles in the two processes (two compiles share the 2-core CI machine)
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS=CHEAP_XLA_FLAGS)
    for k in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"):
        env.pop(k, None)
    cmd = lambda i: [sys.executable, "-m", "jaxdet", "train", "--preset", "tiny", "--train", tr_ann,  # noqa: E731
                     "--images-root", tr_img, "--workdir", work, "--coordinator", f"localhost:{port}",
                     "--num-processes", "2", "--process-id", str(i), "--set", *TINY, "steps=1", "lr=0.01"]
    procs = [subprocess.Popen(cmd(i), env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in (0, 1)]
    outs = []
    try:
        for p in procs:
            outs.append(p.communicate(timeout=900))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    for p, (o, e) in zip(procs, outs):
        assert p.returncode == 0, o[-2000:] + e[-4000:]
    assert "2 processes, 2 devices" in outs[0][0] and "model exported" in outs[0][0]
    own = [ln for ln in outs[1][0].splitlines() if ln.strip() and not ln.startswith("[Gloo]")]
    assert own == [], own                                       # process 1 reports nothing of its own
    summary = json.load(open(os.path.join(work, "train_summary.json")))
    assert summary["step"] == 1 and len(summary["devices"]) == 2
    assert len(open(os.path.join(work, "train_log.jsonl")).read().splitlines()) == 1
    assert os.listdir(os.path.join(work, "checkpoints")) == ["1"]
    assert os.path.isfile(os.path.join(work, "model", "meta.json"))
    one = one_step
    for k in ("loss", "rpn_cls", "rpn_reg", "head_cls", "head_reg", "rpn_pos", "roi_fg"):
        np.testing.assert_allclose(summary["last"][k], one[k], rtol=1e-5, err_msg=k)
    np.testing.assert_allclose(summary["last"]["grad_norm"], one["grad_norm"], rtol=1e-4)
