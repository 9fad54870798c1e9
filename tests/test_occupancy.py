"""jaxhand.perception.occupancy: the depth readings no modelled object explains, as static boxes, checked against the
simulator's ground truth (the rendered scene's true objects)."""
import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from jaxhand.app import demo  # noqa: E402
from jaxhand.world import objects
from jaxhand.perception import occupancy
from jaxhand.perception import targets
from jaxhand.pipeline import scene_model
from jaxhand.world import scene as sc  # noqa: E402


@pytest.fixture(scope="module")
def frame():
    s = demo.default_scene()
    return s, sc.render(s)


def _footprints(objs):
    return [scene_model.footprint(o.spec, np.asarray(o.pos, np.float64)) for o in objs]


def test_everything_explained_gives_no_box(frame):
    s, f = frame
    centre = np.mean([o.pos[:2] for o in s.objects], axis=0)
    boxes = occupancy.unexplained_boxes(f.depth, f.intrinsics, f.T_world_cam, s.table_z, centre,
                                        _footprints(s.objects), radius=0.5)
    assert boxes.shape == (0, 6)


@pytest.mark.parametrize("target", ["cube", "cup", "bowl", "bottle"])
def test_unmodelled_neighbours_become_boxes_where_they_stand(frame, target):
    # Only the target modelled: every other object within reach shows up as boxes on its own footprint, none
    # elsewhere (nothing invented), none taller than the object, each standing on the table.
    s, f = frame
    t = next(o for o in s.objects if o.spec.kind == target)
    others = [o for o in s.objects if o is not t]
    radius = 0.25
    boxes = occupancy.unexplained_boxes(f.depth, f.intrinsics, f.T_world_cam, s.table_z, t.pos[:2],
                                        _footprints([t]), radius=radius)
    assert boxes.ndim == 2 and boxes.shape[1] == 6 and len(boxes) > 0
    np.testing.assert_allclose(boxes[:, 2] - boxes[:, 5], s.table_z, atol=1e-9)
    owner = []
    for b in boxes:
        d = [np.linalg.norm(b[:2] - np.asarray(o.pos[:2])) - scene_model.footprint(o.spec, np.asarray(o.pos))[1]
             for o in others]
        k = int(np.argmin(d))
        assert d[k] <= 0.015 * np.sqrt(0.5) + 1e-9, (b, d)       # the cell centre within its object's footprint
        assert b[2] + b[5] <= scene_model.footprint(others[k].spec, np.asarray(others[k].pos))[2] + 0.005
        owner.append(k)
    for k, o in enumerate(others):
        fp = scene_model.footprint(o.spec, np.asarray(o.pos))
        if np.linalg.norm(np.asarray(o.pos[:2]) - t.pos[:2]) + fp[1] < radius:   # wholly within reach
            assert k in owner, f"no box on the {o.spec.kind}"


def test_max_boxes_keeps_the_nearest_and_bad_input_is_named(frame):
    s, f = frame
    t = s.objects[0]
    all_ = occupancy.unexplained_boxes(f.depth, f.intrinsics, f.T_world_cam, s.table_z, t.pos[:2],
                                       _footprints([t]))
    few = occupancy.unexplained_boxes(f.depth, f.intrinsics, f.T_world_cam, s.table_z, t.pos[:2],
                                      _footprints([t]), max_boxes=5)
    d_all = np.sort(np.linalg.norm(all_[:, :2] - t.pos[:2], axis=1))
    np.testing.assert_allclose(np.linalg.norm(few[:, :2] - t.pos[:2], axis=1), d_all[:5])
    with pytest.raises(ValueError, match="depth must be"):
        occupancy.unexplained_boxes(f.depth[:-1], f.intrinsics, f.T_world_cam, s.table_z, t.pos[:2])
    with pytest.raises(ValueError, match="finite"):
        occupancy.unexplained_boxes(f.depth, f.intrinsics, f.T_world_cam, s.table_z, [np.nan, 0.0])


def test_neighbour_takes_the_label_that_fits_its_geometry(frame):
    # One neighbour boxed twice, as a ball (higher score) and as a cube: its measured top face is as wide as
    # it is tall, so the validation models it as a cube, not as the detector's first choice.
    from jaxhand.perception import localize

    s, f = frame
    boxes, _ = sc.visible_boxes(f.segmentation, len(s.objects))
    kc = next(i for i, o in enumerate(s.objects) if o.spec.kind == "cube")
    kt = next(i for i, o in enumerate(s.objects) if o.spec.kind == "bowl")
    loc = lambda kind, k: localize.localize(kind, boxes[k], f.depth, f.intrinsics, f.T_world_cam,
                                            table_z=s.table_z)
    located = {0: loc("bowl", kt), 1: loc("ball", kc), 2: loc("cube", kc)}
    dets = [{"score": 0.9}, {"score": 0.8}, {"score": 0.5}]
    fits = {i: localize.plausible(lo) for i, lo in located.items()}
    assert fits == {0: True, 1: False, 2: True}
    obs = targets.perceived_obstacles(located, 0, dets, fits)
    assert [o[0].kind for o in obs] == ["cube"]
    # with no fitting label at all, a relabelling that fits is used
    obs = targets.perceived_obstacles({0: located[0], 1: located[1]}, 0, dets[:2], {0: True, 1: False},
                                        relabel=lambda i, kind: loc(kind, kc))
    assert [o[0].kind for o in obs] == ["cube"]
    assert objects.CLASSES.index("cube") == 0   # (the first class tried)
