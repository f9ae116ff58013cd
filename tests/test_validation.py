"""The protocol-neutral request rules and the typed errors both APIs map."""

from __future__ import annotations

import numpy as np
import pytest

from nerfgrad.scene import Scene
from nerfgrad.validation import (
    InvalidArgument,
    Limits,
    NotFound,
    Overloaded,
    TooLarge,
    check_method,
    check_points,
    check_radii,
    check_scene_name,
)


def test_error_classes_carry_both_protocols_codes() -> None:
    assert (InvalidArgument.http_status, InvalidArgument.grpc_code) == (422, "INVALID_ARGUMENT")
    assert (NotFound.http_status, NotFound.grpc_code) == (404, "NOT_FOUND")
    assert (TooLarge.http_status, TooLarge.grpc_code) == (413, "RESOURCE_EXHAUSTED")
    assert (Overloaded.http_status, Overloaded.grpc_code) == (503, "UNAVAILABLE")
    assert Overloaded("full", retry_after_s=3).retry_after_s == 3


def test_points_accepted_forms() -> None:
    lim = Limits()
    a = check_points([[0, 1, 2], [3.5, 4, 5]], lim)
    assert a.dtype == np.float32 and a.shape == (2, 3) and a.flags.c_contiguous and a.flags.writeable
    b = np.frombuffer(np.arange(6, dtype="<f4").tobytes(), dtype="<f4").reshape(2, 3)  # read-only, as from a body
    assert check_points(b, lim).flags.writeable
    assert check_points(np.zeros((4, 3), np.float64), lim).dtype == np.float32


def test_a_few_points_take_the_short_path_to_the_same_answer() -> None:
    """A control tick's one point is checked in plain Python; the array it gets, and every
    refusal, are the general path's (which a five-point list still takes)."""
    lim = Limits()
    for pts in ([[0, 1, 2]], [(0.1, -0.2, 0.3)], [[1e6, -1e6, 0.0]], [[1, 2, 3]] * 4, [[True, 0, 0]],
                [[1 / 3, 2 / 3, 1e-40]]):
        few = check_points(pts, lim)
        general = np.asarray(pts, dtype=np.float64).astype(np.float32)
        assert few.dtype == np.float32 and few.flags.c_contiguous and few.flags.writeable
        assert np.array_equal(few, general) and few.tobytes() == general.tobytes()
    assert np.array_equal(check_points([[1, 2, 3]] * 5, lim), np.tile(np.float32([1, 2, 3]), (5, 1)))
    for pts, message in (([[0, 0, float("nan")]], "points[0][2] is not finite"),
                         ([[0, 1e6 + 0.01, 0]], "points[0][1] = 1e+06 is beyond the bound"),
                         ([[0, 0]], "shape (N, 3)"), ([], "empty")):
        with pytest.raises(InvalidArgument) as e:
            check_points(pts, lim)
        assert message in e.value.detail
    with pytest.raises(TooLarge):  # the limit holds below the short path's size too
        check_points([[0, 0, 0]] * 2, Limits(max_points=1))


@pytest.mark.parametrize("points,error,message", [
    ([[0, 0]], InvalidArgument, "shape (N, 3), got [1, 2]"),
    ([[0, 0, 0], [1, 1]], InvalidArgument, "[x, y, z] triples"),
    ([], InvalidArgument, "empty"),
    ([0, 0, 0], InvalidArgument, "shape (N, 3), got [3]"),
    ("0,0,0", InvalidArgument, "list of [x, y, z] triples"),
    ([[0, 0, float("nan")]], InvalidArgument, "points[0][2] is not finite"),
    ([[0, 0, 0], [float("-inf"), 0, 0]], InvalidArgument, "points[1][0] is not finite"),
    ([[1e39, 0, 0]], InvalidArgument, "points[0][0] = 1e+39 is beyond the bound of +-1e+06 world units"),
    ([[0, 1e6 + 0.01, 0]], InvalidArgument, "points[0][1] = 1e+06 is beyond the bound"),  # before float32 rounds it
    (np.array([[0, 0, -2e6]], np.float32), InvalidArgument, "points[0][2] = -2e+06 is beyond the bound"),
    ([[0, 0, 0]] * 11, TooLarge, "11 points in 'points', more than the limit of 10"),
    (np.zeros((11, 3)), TooLarge, "more than the limit of 10"),
])
def test_points_rejected(points, error, message: str) -> None:
    with pytest.raises(error) as e:
        check_points(points, Limits(max_points=10))
    assert message in e.value.detail and e.value.field == "points"


def test_radii(scene: Scene) -> None:
    lo, hi = scene.radius_range.world
    assert np.array_equal(check_radii(scene, 3, radius=0.1), np.full(3, 0.1, np.float32))
    assert np.array_equal(check_radii(scene, 2, radii=[lo, hi]), np.array([lo, hi], np.float32))
    cases = [
        (dict(), "exactly one of 'radius'"),
        (dict(radius=0.1, radii=[0.1, 0.1]), "exactly one of 'radius'"),
        (dict(radius=lo / 2), "outside the scene's trained range [0.0075, 0.375]"),
        (dict(radius=hi * 1.01), "outside the scene's trained range"),
        (dict(radius=float("nan")), "finite number"),
        (dict(radius=True), "finite number"),
        (dict(radii=[0.1]), "one value per point (2)"),
        (dict(radii=[0.1, float("inf")]), "radii[1] is not finite"),
        (dict(radii=[0.1, 1.0]), "radii[1] = 1 is outside"),
        (dict(radii=[[0.1], [0.1]]), "one value per point"),
    ]
    for kw, message in cases:
        with pytest.raises(InvalidArgument) as e:
            check_radii(scene, 2, **kw)
        assert message in e.value.detail, (kw, e.value.detail)


def test_method_and_scene_name(scene: Scene) -> None:
    assert check_method(scene, None) == "bisection" and check_method(scene, "logit") == "logit"
    with pytest.raises(InvalidArgument, match="unknown distance method 'exact'"):
        check_method(scene, "exact")
    assert check_scene_name("lego") == "lego"
    for bad in ("../etc", "Lego", "", "a" * 65):
        with pytest.raises(NotFound, match="no scene named"):
            check_scene_name(bad)


def test_limits_must_be_positive() -> None:
    with pytest.raises(ValueError):
        Limits(max_points=0)
