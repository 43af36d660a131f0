"""The problem builder for N cameras × F frames: frames matched by name, padding, the camera
graph, bad views. Host-side NumPy only (nothing is compiled)."""

import numpy as np
import pytest

from jaxcal import InputError
from jaxcal.calib.problem import build_problem, coarse_size, fit_size, pad_views
from jaxcal.calib.synthetic import synthetic_problem
from jaxcal.models import make_camera, model_from_name

SIZE = (640, 480)
CAMERA = make_camera(model_from_name("opencv5"), np.array([[600.0, 0, 320], [0, 600, 240],
                                                           [0, 0, 1]]), [-0.1, 0.02, 0, 0, 0])
SP = synthetic_problem(CAMERA, SIZE, n_views=10, board=(6, 4), seed=3)
FRAMES = [f"f{i}" for i in range(10)]


def _camera(frames, drop_points=None):
    """A camera's views of the listed frames (the same synthetic views, named by frame)."""
    idx = [FRAMES.index(f) for f in frames]
    objs = [SP.object_points[i] for i in idx]
    imgs = [SP.image_points[i] for i in idx]
    if drop_points is not None:
        k = frames.index(drop_points)
        objs[k], imgs[k] = objs[k][:3], imgs[k][:3]
    return objs, imgs, SIZE, list(frames)


def test_frames_are_matched_across_cameras():
    cams = [_camera(["f0", "f1", "f2", "f3"]), _camera(["f3", "f2", "f4", "f5"]),
            _camera(["f5", "f6", "f7"])]
    p = build_problem(cams)
    assert p.frame_names == tuple(f"f{i}" for i in range(8))
    seen = np.zeros((3, 8), bool)
    seen[0, :4] = seen[1, 2:6] = seen[2, 5:8] = True
    np.testing.assert_array_equal(p.seen, seen)
    P = p.padded(8, 32)
    assert P.o.shape == (3, 8, 32, 3) and P.w.shape == (3, 8, 32)
    n = SP.object_points[0].shape[0]
    np.testing.assert_array_equal(P.w.sum(axis=-1), np.where(seen, n, 0))
    for c, cam in enumerate(cams):
        for o, q, name in zip(cam[0], cam[1], cam[3], strict=True):
            f = p.frame_names.index(name)
            np.testing.assert_array_equal(P.o[c, f, :n], o)
            np.testing.assert_array_equal(P.q[c, f, :n], q)
    assert np.all(np.isfinite(P.o)) and np.all(np.isfinite(P.q))


def test_one_camera_is_the_plain_padding():
    cam = _camera(FRAMES[:5])
    p = build_problem([cam])
    P, ref = p.padded(8, 32), pad_views(p.cameras, 8, 32)
    for a, b in ((P.o, ref.o), (P.q, ref.q), (P.w, ref.w)):
        np.testing.assert_array_equal(a, b)


def test_cameras_not_linked_to_camera_0_are_named():
    cams = [_camera(["f0", "f1", "f2"]), _camera(["f2", "f3", "f4"]), _camera(["f7", "f8", "f9"])]
    with pytest.raises(InputError, match=r"cameras \['right'\] share no frame with 'left'"):
        build_problem(cams, ["left", "mid", "right"])


def test_bad_views_raise_or_drop_per_camera():
    cams = [_camera(["f0", "f1", "f2", "f3"]), _camera(["f2", "f3", "f4", "f5"], drop_points="f4")]
    with pytest.raises(InputError, match="camera 1: f4: needs at least 4 points, got 3"):
        build_problem(cams)
    p = build_problem(cams, on_bad_view="drop")
    assert p.cameras[1].view_names == ("f2", "f3", "f5")
    assert p.cameras[1].dropped_views == (("f4", "needs at least 4 points, got 3"),)
    assert "f4" not in p.frame_names


def _views(frames=FRAMES[:5]):
    objs, imgs, _, names = _camera(frames)
    return [o.copy() for o in objs], [q.copy() for q in imgs], names


def test_image_points_must_fit_the_image_size():
    objs, imgs, names = _views()
    with pytest.raises(InputError, match=r"outside the 480x640 image \(width and height swapped"):
        build_problem([(objs, imgs, (480, 640), names)])
    with pytest.raises(InputError, match=r"outside the 320x240 image \(wrong image_size"):
        build_problem([(objs, imgs, (320, 240), names)])
    imgs[2][5] = 1e12  # one wild point
    with pytest.raises(InputError, match="outside the 640x480 image"):
        build_problem([(objs, imgs, SIZE, names)])


@pytest.mark.parametrize(
    "mutate,reason",
    [
        (lambda o, q: (o.__setitem__(3, o[2]), q), "a board point is listed twice"),
        (lambda o, q: (o, q.__setitem__(3, q[2])), "two corners coincide"),
        (lambda o, q: (o, q.__setitem__(slice(None), q[0])), "image points are collinear"),
    ],
)
def test_coincident_points_make_a_bad_view(mutate, reason):
    objs, imgs, names = _views()
    mutate(objs[1], imgs[1])
    with pytest.raises(InputError, match=f"f1: {reason}"):
        build_problem([(objs, imgs, SIZE, names)])
    p = build_problem([(objs, imgs, SIZE, names)], on_bad_view="drop")
    assert p.cameras[0].view_names == ("f0", "f2", "f3", "f4")


def test_a_duplicated_view_is_a_bad_view():
    objs, imgs, names = _views()
    objs.append(objs[2].copy())
    imgs.append(imgs[2].copy())
    names.append("f2 again")
    with pytest.raises(InputError, match="f2 again: the same image points as f2"):
        build_problem([(objs, imgs, SIZE, names)])
    assert "f2 again" not in build_problem([(objs, imgs, SIZE, names)],
                                           on_bad_view="drop").frame_names


def test_fit_size_pads_less_than_coarse_size():
    # the bundled 13 views of 54 points: no view padding, points to a multiple of 8
    assert fit_size(13, 54) == (13, 56)
    assert coarse_size(13, 54) == (16, 64)
    assert fit_size(4, 54) == (8, 56) and fit_size(20, 70) == (24, 80)
    assert fit_size(30, 476) == (32, 480) and fit_size(9, 3) == (9, 8)
    for v in range(3, 41):
        for n in (4, 35, 54, 63, 64, 65, 70, 129, 476):
            V, N = fit_size(v, n)
            cV, cN = coarse_size(v, n)
            assert v <= V <= cV and n <= N <= cN
