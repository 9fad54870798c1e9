"""generate_anchors against a float64 NumPy transcription of torchvision's AnchorGenerator."""
import numpy as np
import pytest

from jaxdet import ops


def ref_anchors(hw, stride, sizes, ratios):
    out = []
    for y in range(hw[0]):
        for x in range(hw[1]):
            for r in ratios:
                for s in sizes:
                    w = s / np.sqrt(r)
                    h = s * np.sqrt(r)
                    base = np.round(np.array([-w, -h, w, h]) / 2)
                    out.append(base + np.array([x, y, x, y], np.float64) * stride)
    return np.array(out)


@pytest.mark.parametrize("sizes,ratios", [((128, 256, 512), (0.5, 1.0, 2.0)), ((8, 16, 32, 64), (1.0,)),
                                          ((32,), (0.5, 2.0))])
def test_matches_reference(sizes, ratios):
    got = ops.generate_anchors((3, 5), 16, sizes, ratios)
    assert got.dtype == np.float32 and got.shape == (3 * 5 * len(sizes) * len(ratios), 4)
    np.testing.assert_allclose(got, ref_anchors((3, 5), 16, sizes, ratios), atol=1e-4)


def test_torchvision_base_anchor_values():
    # torchvision AnchorGenerator(((128, 256, 512),), ((0.5, 1.0, 2.0),)).cell_anchors[0][:3]
    base = ops.base_anchors((128, 256, 512), (0.5, 1.0, 2.0))
    np.testing.assert_array_equal(base[:3], [[-91, -45, 91, 45], [-181, -91, 181, 91], [-362, -181, 362, 181]])
    np.testing.assert_array_equal(base[4], [-128, -128, 128, 128])


def test_order_lines_up_with_rpn_reshape():
    h, w, sizes, ratios, k = 2, 3, (16, 32), (0.5, 1.0, 2.0), 4
    a = ops.num_anchors(sizes, ratios)
    anchors = ops.generate_anchors((h, w), 8, sizes, ratios)
    # A 1x1 conv writes, at position (y, x), channel a*k + j for anchor a's coordinate j.
    conv = np.zeros((1, h, w, a * k), np.float32)
    for y in range(h):
        for x in range(w):
            for ai in range(a):
                conv[0, y, x, ai * k:(ai + 1) * k] = ops.base_anchors(sizes, ratios)[ai] + [8 * x, 8 * y] * 2
    np.testing.assert_array_equal(conv.reshape(1, h * w * a, k)[0], anchors)


def test_rectangular_stride_and_errors():
    got = ops.generate_anchors((2, 2), (4, 8), (10,), (1.0,))
    np.testing.assert_array_equal(got[:, :2], [[-5, -5], [3, -5], [-5, -1], [3, -1]])
    for bad in [dict(feature_hw=(0, 3)), dict(feature_hw=(2,)), dict(stride=0), dict(sizes=()),
                dict(ratios=(-1.0,))]:
        kw = dict(feature_hw=(2, 2), stride=16, sizes=(32,), ratios=(1.0,))
        kw.update(bad)
        with pytest.raises(ValueError):
            ops.generate_anchors(**kw)
