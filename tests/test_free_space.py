"""The free-space loss along a capture's sight lines (issue 38): it clears the space a camera saw a
point through, and nothing else."""

from __future__ import annotations

import numpy as np
import torch

from nerfgrad.pipeline.nerf.free_space import STOP_CELLS, SightLines
from nerfgrad.pipeline.nerf.grid import GridNeRF, GridNerfConfig

LO, HI = (-1.0, -1.0, -1.0), (1.0, 1.0, 1.0)
RES = 16
CELL = 2.0 / (RES - 1)
WALL_X = 0.5  # the observed points lie on the plane x = 0.5


def _lines() -> SightLines:
    """Cameras outside the box at x = -3 looking along +x at points on the plane x = 0.5, |y|, |z| <= 0.5."""
    yz = np.stack(np.meshgrid(np.linspace(-0.5, 0.5, 6), np.linspace(-0.5, 0.5, 6)), -1).reshape(-1, 2)
    pts = np.column_stack([np.full(len(yz), WALL_X), yz])
    cams = pts + np.array([-3.5, 0.0, 0.0])
    return SightLines(np.stack([cams, pts], 1), LO, HI, STOP_CELLS * CELL)


def test_samples_lie_on_the_lines_inside_the_box_and_stop_short_of_the_points() -> None:
    lines = _lines()
    assert len(lines) == lines.lines == 36
    x = lines.sample(20000, torch.Generator().manual_seed(0))
    assert (x >= -1.0 - 1e-6).all() and (x <= 1.0 + 1e-6).all()
    assert float(x[:, 0].min()) < -0.99 and float(x[:, 0].max()) <= WALL_X - STOP_CELLS * CELL + 1e-5
    assert (x[:, 1:].abs() <= 0.5 + 1e-6).all()  # along the lines: y and z are the points'
    # a line that ends before the box, and one whose free part ends at its stop, keep nothing
    short = SightLines(np.array([[[-3.0, 0, 0], [-1.5, 0, 0]], [[-3.0, 0, 0], [-1.0 + 0.01, 0, 0]]]), LO, HI, 0.1)
    assert len(short) == 0 and short.lines == 2


def test_the_loss_clears_the_sight_lines_and_leaves_space_behind_and_beside_them() -> None:
    torch.manual_seed(0)
    model = GridNeRF(GridNerfConfig(density_res=RES, feature_res=8, view_dependent=False, lo=LO, hi=HI))
    lines = _lines()
    opt = torch.optim.Adam(model.grid_parameters(), lr=0.1)
    gen = torch.Generator().manual_seed(1)
    for _ in range(150):
        loss = lines.loss(model.density, 2048, gen)
        opt.zero_grad()
        loss.backward()
        opt.step()
    g = torch.Generator().manual_seed(2)
    with torch.no_grad():
        on = model.density(lines.sample(4000, g))
        behind = model.density(torch.rand(4000, 3, generator=g) * torch.tensor([0.2, 1.0, 1.0])
                               + torch.tensor([0.8, -0.5, -0.5]))  # x in [0.8, 1]: behind the wall the points are on
        beside = model.density(torch.rand(4000, 3, generator=g) * torch.tensor([2.0, 0.2, 2.0])
                               + torch.tensor([-1.0, 0.8, -1.0]))  # y in [0.8, 1]: two cells off every line
        left = float(lines.loss(model.density, 4000, g))
    fog = model.config.density_init
    assert float(on.median()) < 0.1 * fog, float(on.median())
    assert abs(float(behind.median()) - fog) < 0.05 * fog and abs(float(beside.median()) - fog) < 0.05 * fog
    assert left < 0.1 * lines.mean_span * fog


def test_nerf_train_on_a_phone_capture_clears_its_sight_lines_with_the_loss_and_not_without(tmp_path, capsys) -> None:
    """`nerf train` reads the capture's sparse model itself: the same run with and without the
    loss, judged on the held-out fifth's lines (never trained on)."""
    from nerfgrad.commands.nerf import main_train
    from nerfgrad.evidence import read_capture, sight_lines
    from nerfgrad.pipeline.nerf.artifact import load_nerf
    from tools.synth.environments import floor
    from tools.synth.phone import PhoneConfig, write_capture

    data = tmp_path / "phone"
    write_capture(floor(0), data, PhoneConfig(frames=16, width=192, height=108, points=5000,
                                                              keypoint_sigma_px=0.3), progress=False)
    box = "-1.5,-1.5,-1.2,1.5,1.5,0.7"
    flags = ["--data", str(data), "--resolution", "48", f"--box={box}", "--density-res", "24", "--feature-res", "12",
             "--samples", "32", "--steps", "40", "--batch-rays", "256", "--threads", "1"]
    depth = {}
    for w in ("0", "0.1"):
        main_train([*flags, "--free-space", w, "--run-dir", str(tmp_path / f"run{w}"), "--export", str(tmp_path / w)])
        log = capsys.readouterr().out
        assert ("free-space loss, weight 0.1:" in log) == (w == "0.1")
        model = load_nerf(tmp_path / w)[0]
        held = SightLines(sight_lines(read_capture(data), held=True), (-1.5, -1.5, -1.2), (1.5, 1.5, 0.7), 0.3)
        with torch.no_grad():
            depth[w] = float(held.loss(model.density, 8000, torch.Generator().manual_seed(0)))
    assert depth["0.1"] < 0.5 * depth["0"], depth
