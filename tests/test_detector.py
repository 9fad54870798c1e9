"""Detector (mixed sizes, one compile per bucket, original coordinates, bad input), checkpoint round trip,
preprocessing transforms and draw_detections."""
import json

import jax
import numpy as np
import pytest
from flax import nnx

import jaxdet
from jaxdet.data import transforms as T
from jaxdet.data.loader import normalize_on_device, resize_pad_uint8

NAMES = ["cube", "cup", "bowl"]


@pytest.fixture(scope="module")
def model():
    # score_threshold 0 keeps an untrained model's (near-uniform) detections so there is something to check
    m = jaxdet.build("tiny", 3, rngs=nnx.Rngs(jax.random.key(0, impl="unsafe_rbg")), score_threshold=0.0)
    m.eval()
    return m


@pytest.fixture(scope="module")
def detector(model):
    return jaxdet.Detector(model, NAMES)


def image(h, w, seed=0):
    return np.random.default_rng(seed).integers(0, 256, size=(h, w, 3), dtype=np.uint8)


def test_mixed_sizes_compile_once_per_bucket(detector):
    cfg = detector.model.config
    assert detector.buckets == ((96, 128), (128, 96))
    imgs = [image(480, 640, 0), image(640, 480, 1), image(300, 400, 2), image(200, 150, 3), image(90, 120, 4),
            image(1000, 700, 5)]
    outs = detector.detect(imgs)
    assert len(outs) == len(imgs)
    assert dict(detector.traces) == {(1, 96, 128): 1, (1, 128, 96): 1}  # two buckets, two traces
    detector.detect([image(123, 77, 6), image(50, 60, 7)])
    assert detector.num_compiles == 2
    for im, out in zip(imgs, outs):
        h, w = im.shape[:2]
        n = len(out["scores"])
        assert 0 < n <= cfg.max_detections
        assert out["boxes"].shape == (n, 4) and out["labels"].dtype == np.int32
        assert out["class_names"] == [NAMES[k] for k in out["labels"]]
        assert np.all(out["boxes"][:, 0::2] <= w) and np.all(out["boxes"][:, 1::2] <= h)
        assert np.all(out["boxes"] >= 0) and np.all(np.diff(out["scores"]) <= 1e-6)


def test_single_image_and_batch_agree_with_direct_model_call(model, detector):
    im = image(300, 400, 8)
    one = detector.detect(im)
    assert isinstance(one, dict)
    # the same pipeline done by hand: resize into the bucket, run the model, scale boxes back
    padded, scale, hw = T.resize_to_bucket(im, 96, 128, detector.buckets)
    assert padded.shape == (96, 128, 3) and hw == (96, 128) and scale == pytest.approx(0.32)
    # (normalized on the host, the model called directly: the Detector sends uint8 and normalizes on device)
    ref = nnx.jit(lambda mm, x, h: mm.detect_batch(x, h))(model, padded[None], np.asarray([hw], np.float32))
    n = int(ref["num"][0])
    np.testing.assert_allclose(one["boxes"], np.asarray(ref["boxes"][0, :n]) / scale, rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(one["scores"], np.asarray(ref["scores"][0, :n]), rtol=1e-5, atol=1e-6)
    batched = jaxdet.Detector(model, NAMES, batch_size=4)
    outs = batched.detect([im, image(240, 330, 9), im])  # one bucket, one padded batch of 4
    assert dict(batched.traces) == {(4, 96, 128): 1}
    for out in (outs[0], outs[2]):
        np.testing.assert_allclose(out["boxes"], one["boxes"], rtol=1e-4, atol=1e-2)
        np.testing.assert_allclose(out["scores"], one["scores"], rtol=1e-4, atol=1e-5)


def test_per_image_and_batch_upload_give_bitwise_equal_detections(model):
    """upload="per_image" (the default: each image copied to the device by its host thread, stacked there) and
    upload="batch" (one host-assembled copy) feed the model the same bytes, a partial last batch included."""
    imgs = [image(300, 400, 20), image(240, 330, 22), image(90, 120, 23)]  # one bucket: one compile per form
    got = {u: jaxdet.Detector(model, NAMES, batch_size=2, upload=u).detect(imgs) for u in ("per_image", "batch")}
    for a, b in zip(got["per_image"], got["batch"]):
        for k in ("boxes", "scores", "labels"):
            np.testing.assert_array_equal(a[k], b[k])
    with pytest.raises(ValueError, match="upload must be"):
        jaxdet.Detector(model, NAMES, upload="pinned")


def test_bf16_detector_holds_bf16_weights_with_bitwise_equal_detections():
    """A bfloat16 model's Detector stores its conv / linear weights in bfloat16 (cast once, not per call) and
    returns exactly the float32-parameter model's detections; the caller's model keeps float32."""
    m = jaxdet.build("tiny", 3, rngs=nnx.Rngs(jax.random.key(1, impl="unsafe_rbg")), score_threshold=0.0,
                     dtype="bfloat16")
    m.eval()
    det = jaxdet.Detector(m, NAMES)
    dtypes = lambda st: {str(x.dtype) for x in jax.tree.leaves(nnx.state(st, nnx.Param))}  # noqa: E731
    assert dtypes(m) == {"float32"}
    held = nnx.merge(det._graphdef, det._state)
    assert held.backbone.layers["conv1_1"].conv.kernel[...].dtype == np.dtype("bfloat16")
    assert held.box_head.fc6.bias[...].dtype == np.dtype("bfloat16")
    assert held.fusion.norm4.scale[...].dtype == np.float32  # float32 L2 normalization: left alone
    padded, _, hw = resize_pad_uint8(image(300, 400, 3), 96, 128, det.buckets)
    hw = np.asarray([hw], np.float32)
    want = nnx.jit(lambda mm, x, h: mm.detect_batch(normalize_on_device(x, h), h))(m, padded[None], hw)
    got = det._run(det._state, padded[None], hw)
    for k in want:
        np.testing.assert_array_equal(np.asarray(got[k]), np.asarray(want[k]), err_msg=k)


def test_stream_of_paths_and_arrays_equals_detect(model, tmp_path):
    """detect_stream: file paths and arrays mixed, buckets changing mid-stream, a generator consumed lazily;
    the same detections, in input order, as detect() of the decoded list; a bad path is named."""
    import cv2

    det = jaxdet.Detector(model, NAMES, batch_size=2, threads=2)
    imgs = [image(300, 400, 10), image(400, 300, 11), image(240, 330, 12), image(200, 260, 13), image(500, 380, 14)]
    paths = []
    for k, im in enumerate(imgs[:3]):
        paths.append(str(tmp_path / f"{k}.png"))
        cv2.imwrite(paths[-1], cv2.cvtColor(im, cv2.COLOR_RGB2BGR))   # lossless: the same pixels come back
    want = det.detect(imgs)
    pulled = []

    def source():
        for k, x in enumerate(paths + imgs[3:]):
            pulled.append(k)
            yield x

    got = list(det.detect_stream(source(), progress=True, total=len(imgs)))
    assert len(got) == len(imgs)
    for g, w in zip(got, want):
        np.testing.assert_array_equal(g["boxes"], w["boxes"])
        np.testing.assert_array_equal(g["scores"], w["scores"])
        assert g["class_names"] == w["class_names"]
    assert set(det.traces) == {(2, 96, 128), (2, 128, 96)}
    pulled.clear()

    def endless():
        while True:
            pulled.append(1)
            yield imgs[0]

    next(det.detect_stream(endless()))    # the first result needs a bounded read-ahead, not the whole stream
    assert len(pulled) <= det.batch_size * (det.prefetch + 2) + 1
    with pytest.raises(FileNotFoundError, match="nope.png"):
        list(det.detect_stream([imgs[0], str(tmp_path / "nope.png")]))
    with pytest.raises(ValueError, match=r"images\[1\]"):
        list(det.detect_stream([imgs[0], np.zeros((8, 8, 4), np.uint8)]))
    with pytest.raises(ValueError, match="prefetch"):
        jaxdet.Detector(model, NAMES, prefetch=0)


def test_bad_input_is_named(detector):
    with pytest.raises(TypeError, match="dtype float32"):
        detector.detect(np.zeros((32, 32, 3), np.float32))
    bad = np.zeros((32, 32, 3), np.float32)
    bad[3, 3, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        detector.detect(bad)
    with pytest.raises(ValueError, match="4 channels"):
        detector.detect(np.zeros((32, 32, 4), np.uint8))
    with pytest.raises(ValueError, match="rank 3"):
        detector.detect(np.zeros((32, 32), np.uint8))
    with pytest.raises(ValueError, match="empty image"):
        detector.detect(np.zeros((0, 32, 3), np.uint8))
    with pytest.raises(ValueError, match=r"images\[1\]"):
        detector.detect([image(32, 32), np.zeros((32, 32, 1), np.uint8)])
    with pytest.raises(ValueError, match="empty list"):
        detector.detect([])
    with pytest.raises(TypeError, match="expected a uint8"):
        detector.detect("cat.jpg")
    with pytest.raises(ValueError, match="class names"):
        jaxdet.Detector(detector.model, NAMES[:2])


def test_checkpoint_round_trip_is_atomic(model, detector, tmp_path):
    path = tmp_path / "model"
    jaxdet.save_model(path, model, NAMES, extra={"step": 3})
    jaxdet.save_model(path, model, NAMES, extra={"step": 4})  # replaces in place
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model"]  # no tmp / old siblings left
    meta = json.loads((path / "meta.json").read_text())
    assert meta["class_names"] == NAMES and meta["extra"] == {"step": 4} and meta["num_classes"] == 3
    loaded, meta2 = jaxdet.load_model(path)
    assert loaded.config == model.config and meta2["class_names"] == NAMES
    a = jax.tree.leaves(nnx.state(model, nnx.Param))
    b = jax.tree.leaves(nnx.state(loaded, nnx.Param))
    assert len(a) == len(b) and all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(a, b))
    det = jaxdet.Detector.load(path)
    im = image(240, 320, 10)
    np.testing.assert_allclose(det.detect(im)["boxes"], detector.detect(im)["boxes"], rtol=1e-5, atol=1e-3)
    with pytest.raises(ValueError, match="class names"):
        jaxdet.save_model(tmp_path / "m2", model, NAMES[:1])
    with pytest.raises(FileNotFoundError, match="meta.json"):
        jaxdet.load_model(tmp_path / "nothing")
    assert not (tmp_path / "m2").exists()


def test_transforms():
    im = image(480, 640)
    padded, scale, hw = T.resize_to_bucket(im, 600, 1000, jaxdet.default_config().shape_buckets)
    assert scale == pytest.approx(1.25) and hw == (600, 800) and padded.shape == (608, 800, 3)
    np.testing.assert_array_equal(padded[600:], 0)  # padding is the mean colour (0 after normalisation)
    assert T.choose_bucket((600, 1000), jaxdet.default_config().shape_buckets) == (608, 1024)
    x = image(4, 5)
    want = (x.astype(np.float64) / 255 - [0.485, 0.456, 0.406]) / [0.229, 0.224, 0.225]
    np.testing.assert_allclose(T.normalize(x), want, rtol=1e-5, atol=1e-6)
    assert T.resize_scale(100, 2000, 600, 1000) == pytest.approx(0.5)
    b = np.asarray([[10, 20, 30, 40]], np.float32)
    np.testing.assert_array_equal(T.hflip_boxes(b, 100), [[70, 20, 90, 40]])
    np.testing.assert_array_equal(T.unscale_boxes(T.scale_boxes(b, 2.0), 2.0, (30, 100)), [[10, 20, 30, 30]])
    with pytest.raises(ValueError, match="no shape bucket"):
        T.choose_bucket((700, 700), [(600, 600)])


def test_draw_detections():
    im = np.zeros((100, 120, 3), np.uint8)
    out = jaxdet.draw_detections(im, np.asarray([[10, 20, 60, 80]]), np.asarray([0.9]), np.asarray([1]), NAMES)
    assert out.shape == im.shape and out.dtype == np.uint8
    assert np.all(im == 0)  # input untouched
    assert out[50, 10].any() and out[80, 35].any() and not out[50, 35].any()  # edges drawn, inside clear
    empty = jaxdet.draw_detections(im, np.zeros((0, 4)), np.zeros(0), np.zeros(0, int), NAMES)
    np.testing.assert_array_equal(empty, im)
    with pytest.raises(ValueError, match="labels outside"):
        jaxdet.draw_detections(im, np.asarray([[1, 2, 3, 4]]), [0.5], [7], NAMES)
    with pytest.raises(TypeError, match="dtype"):
        jaxdet.draw_detections(im.astype(np.float32), np.zeros((0, 4)), [], [], NAMES)
