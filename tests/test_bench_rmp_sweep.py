"""bench.rmp_sweep's choice of a scene's RMP defaults: a setting with a ground-truth collision is
never chosen over a clean one, however many more pairs it reaches."""

from __future__ import annotations

from bench.rmp_sweep import choose


def row(successes: int, collisions: int, stalled: int, eta: float) -> dict:
    return {"obstacle_eta_rep": eta, "obstacle_nu_rep": 0.05, "pairs": 200, "successes": successes,
            "collisions": collisions, "stalled": stalled}


def test_a_clean_setting_beats_one_that_reaches_more_by_colliding():
    rows = [row(190, 1, 2, 10.0), row(185, 0, 9, 15.0), row(180, 0, 3, 30.0)]
    assert choose(rows)["obstacle_eta_rep"] == 15.0


def test_stalls_break_a_tie_in_successes():
    rows = [row(185, 0, 9, 15.0), row(185, 0, 4, 30.0)]
    assert choose(rows)["obstacle_eta_rep"] == 30.0


def test_where_every_setting_collides_the_fewest_collisions_among_the_most_successes_wins():
    rows = [row(190, 2, 1, 10.0), row(190, 1, 5, 15.0), row(170, 1, 0, 30.0)]
    assert choose(rows)["obstacle_eta_rep"] == 15.0
