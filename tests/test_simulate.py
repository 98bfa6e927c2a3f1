"""Tests of microdepth.simulate: each checks a physical property or a file contract."""

from __future__ import annotations

import json
from pathlib import Path
from typing import ClassVar

import cv2
import numpy as np
import pytest
import torch

from microdepth._errors import ConfigError, InputError
from microdepth.simulate import (
    Camera,
    Microscope,
    Optics,
    Pose,
    Robot,
    Sample,
    Sphere,
    create_robot,
    list_robots,
    render,
    render_scan,
    simulate_dataset,
    source_points,
)
from microdepth.simulate._sample import occupancy_slices


@pytest.fixture(autouse=True)
def _two_threads():
    old = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(old)


def _ball(radius_um: float, n_rel: float = 1.14, n_medium: float = 1.333) -> Robot:
    return Robot("ball", (Sphere((0.0, 0.0, 0.0), radius_um),), n_particle=n_medium * n_rel)


# --------------------------------------------------------------------------- sample


class TestSample:
    @pytest.mark.parametrize("name", ["dumbbell", "cross4", "spring"])
    def test_span_within_design(self, name):
        robot = create_robot(name)
        assert 6.5 <= robot.span_um() <= 11.0
        lo, hi = robot.bounds()
        assert np.all(hi > lo)

    @pytest.mark.parametrize("name", ["dumbbell", "cross4", "spring"])
    def test_occupancy_volume_matches_sdf(self, name):
        # the partial-volume occupancy integrates to the solid's volume (Monte Carlo check)
        robot = create_robot(name)
        pixel, dz = 0.05, 0.1
        sl = occupancy_slices(robot, Pose(), grid=256, pixel_um=pixel, dz_um=dz)
        volume = float(sl.occupancy.sum()) * pixel * pixel * dz
        rng = np.random.default_rng(0)
        lo, hi = robot.bounds()
        pts = rng.uniform(lo, hi, size=(200_000, 3)).astype(np.float32)
        mc = float(np.mean(robot.sdf(pts) < 0)) * float(np.prod(hi - lo))
        assert volume == pytest.approx(mc, rel=0.03)

    def test_sphere_volume(self):
        sl = occupancy_slices(_ball(1.2), Pose(), grid=96, pixel_um=0.05, dz_um=0.1)
        volume = float(sl.occupancy.sum()) * 0.05 * 0.05 * 0.1
        assert volume == pytest.approx(4 / 3 * np.pi * 1.2**3, rel=0.01)

    def test_rotation_turns_the_picture(self):
        # the dumbbell's balls lie along the columns; 90 degrees puts them along the rows
        robot = create_robot("dumbbell")
        sl = occupancy_slices(robot, Pose(rotation_deg=90), grid=256, pixel_um=0.05)
        proj = sl.occupancy.sum(axis=0)
        assert proj.shape[0] > 1.5 * proj.shape[1]

    def test_unknown_robot_lists_valid(self):
        with pytest.raises(ConfigError, match="valid robots: cross4, dumbbell, spring"):
            create_robot("blob")

    def test_registry(self):
        assert {"dumbbell", "cross4", "spring"} <= set(list_robots())


# --------------------------------------------------------------------------- optics


class TestOptics:
    def test_source_points_on_bins_inside_condenser(self):
        bins, weights = source_points(0.25, 0.55, n_points=7, df=0.05)
        assert bins.shape == (7, 2) and weights.sum() == pytest.approx(1.0)
        radius = np.hypot(bins[:, 0], bins[:, 1]) * 0.05
        assert np.all(radius <= 0.25 / 0.55 + 0.05)
        bins19, _ = source_points(0.25, 0.55, n_points=19, df=0.05)
        assert len(bins19) == 19

    def test_ball_lens_paraxial_focus(self):
        # the exit wavefront of a ball of n_rel 1.14 converges to f = n R / (2 (n - 1)) = 4.07 R
        radius = 1.5
        optics = Optics(condenser_na=0.0, n_source=1, pixel_um=0.05, defocus_scale=1.0)
        grid, (spec,) = Microscope(optics, size=64).exit_spectra(Sample(_ball(radius)))
        line = torch.fft.ifft2(spec).numpy()[grid // 2]
        r = (np.arange(grid) - grid // 2) * 0.05
        near = np.abs(r) < 0.35 * radius
        curvature = np.polyfit(r[near], np.unwrap(np.angle(line[near])), 2)[0]
        focus = -(2 * np.pi * 1.333 / 0.55) / (2 * curvature)
        assert focus / radius == pytest.approx(1.14 / (2 * 0.14), rel=0.05)

    def test_ball_lens_on_axis_maximum(self):
        # whole-aperture focus: the bright spot forms behind the ball, between its surface and
        # the paraxial focus (4.1 R); spherical aberration of the full ball pulls it to ~2 R
        radius = 1.5
        optics = Optics(condenser_na=0.0, n_source=1, pixel_um=0.05, defocus_scale=1.0)
        zs = np.linspace(-6 * radius, 6 * radius, 121)
        inten = Microscope(optics, size=64).intensity(Sample(_ball(radius)), zs)
        axis = inten[:, 32, 32]
        z_max = zs[np.argmax(axis)]
        assert 1.0 * radius < z_max < 4.1 * radius
        assert axis.max() > 10.0  # a real focus, far above the background of 1
        assert axis.max() > 4.0 * axis[zs < -radius].max()  # the virtual side has no focus

    def test_weak_phase_object_vanishes_in_focus(self):
        # a weak phase object gives contrast ~ z laplacian(phi): none in focus, odd in z
        robot = _ball(1.5, n_rel=1.0075)
        scope = Microscope(Optics(pixel_um=0.1), size=64)
        zs = np.array([-2.0, 0.0, 2.0])
        inten = scope.intensity(Sample(robot), zs) - 1.0
        std = inten[:, 16:48, 16:48].std(axis=(1, 2))
        assert std[1] < 0.2 * min(std[0], std[2])
        centre = inten[:, 30:35, 30:35].mean(axis=(1, 2))
        assert centre[0] * centre[2] < 0
        assert abs(centre[0] + centre[2]) < 0.35 * abs(centre[2] - centre[0])

    def test_contrast_sign_flips_across_focus(self):
        # a ball is a converging lens: bright focal spot at +3 um, dark core at -3 um
        scope = Microscope(Optics(pixel_um=0.1), size=128)
        inten = scope.intensity(Sample(create_robot("dumbbell")), [-3.0, 3.0]) - 1.0
        ball = inten[:, 62:67, 92:97].mean(axis=(1, 2))  # ball centre at col +3.0 um
        assert ball[0] < -0.2 and ball[1] > 1.0

    def test_robot_contrast_minimum_near_focus(self):
        scope = Microscope(Optics(pixel_um=0.1), size=128)
        zs = np.arange(-4.0, 4.01, 1.0)
        inten = scope.intensity(Sample(create_robot("dumbbell")), zs)
        std = inten[:, 44:84, 20:108].std(axis=(1, 2))
        assert abs(zs[np.argmin(std)]) <= 1.0
        assert std[zs == 0][0] < 0.7 * min(std[zs == -3][0], std[zs == 3][0])

    def test_energy_conservation(self):
        # light is redirected, not absorbed: the mean intensity stays at the background
        scope = Microscope(Optics(pixel_um=0.1), size=128)
        inten = scope.intensity(Sample(create_robot("cross4")), [-4.0, -1.0, 0.0, 2.0, 4.0])
        assert np.all(np.abs(inten.mean(axis=(1, 2)) - 1.0) < 0.01)
        assert np.all(inten >= 0)

    def test_lateral_shift_is_exact(self):
        scope = Microscope(Optics(pixel_um=0.1), size=64)
        sample = Sample(_ball(1.0))
        base = scope.intensity(sample, [1.0])[0]
        moved = scope.intensity(sample, [1.0], np.array([[0.3, -0.5]]))[0]
        assert np.allclose(np.roll(base, (3, -5), axis=(0, 1))[8:-8, 8:-8], moved[8:-8, 8:-8],
                           atol=1e-3)  # fmt: skip

    def test_presets(self):
        hifi = Optics.preset("hifi")
        assert len(hifi.wavelengths_um) == 3 and hifi.n_source >= 19
        with pytest.raises(ConfigError, match="valid presets: fast, hifi"):
            Optics.preset("slow")


# --------------------------------------------------------------------------- camera


class TestCamera:
    def test_noise_level_and_correlation(self):
        cam = Camera(n_dust=0, gradient=0.0, vignetting=0.0, low_freq=0.0)
        rng = np.random.default_rng(0)
        field = cam.illumination((128, 128), rng)
        img = cam.expose(np.ones((128, 128)), field, rng).astype(float)
        assert img.mean() == pytest.approx(79.0, abs=0.3)
        assert 0.8 < img.std() < 1.8  # real frames: 1.2 DN
        d = img - img.mean()
        corr = float((d[:, 1:] * d[:, :-1]).mean() / d.var())
        assert 0.45 < corr < 0.8  # real frames: 0.65

    def test_clipping_and_16_bit(self):
        rng = np.random.default_rng(0)
        cam8 = Camera()
        field = cam8.illumination((32, 32), rng)
        bright = cam8.expose(np.full((32, 32), 10.0), field, rng)
        assert bright.dtype == np.uint8 and bright.max() == 255
        cam16 = Camera(bit_depth=16)
        img16 = cam16.expose(np.ones((32, 32)), field, rng)
        assert img16.dtype == np.uint16 and 60 * 257 < img16.mean() < 100 * 257

    def test_dust_is_dark(self):
        cam = Camera(n_dust=5)
        field = cam.illumination((64, 64), np.random.default_rng(3))
        for r, c, _, _ in field.dust:
            assert field.gain[round(r), round(c)] < 0.97


# --------------------------------------------------------------------------- render


class TestRender:
    def test_render_frame_and_determinism(self):
        a = render("dumbbell", 2.0, seed=5, size=96, optics=Optics(pixel_um=0.1))
        b = render("dumbbell", 2.0, seed=5, size=96, optics=Optics(pixel_um=0.1))
        c = render("dumbbell", 2.0, seed=6, size=96, optics=Optics(pixel_um=0.1))
        assert a.shape == (96, 96) and a.dtype == np.uint8
        assert a.tobytes() == b.tobytes()
        assert a.tobytes() != c.tobytes()

    def test_frame_mean_near_background(self):
        scan = render_scan("spring", [-3.0, 3.0], seed=0, size=128, optics=Optics(pixel_um=0.1))
        empty = Camera().expose(np.ones((128, 128)), scan.illumination, np.random.default_rng(0))
        for img in scan.images:
            assert abs(float(img.mean()) - float(empty.mean())) < 3.0

    def test_scan_drift(self):
        scan = render_scan(
            "dumbbell", [1.0] * 3, size=96, optics=Optics(pixel_um=0.1),
            drift_um_per_frame=(0.0, 0.2), camera=Camera(read_noise_e=0.0, gain_e_per_dn=1e6),
        )  # fmt: skip
        cols = [np.argmax(np.abs(img.astype(float) - 79).sum(axis=0) > 0) for img in scan.images]
        assert scan.shifts_um[-1, 1] == pytest.approx(0.4)
        assert cols[0] <= cols[2]

    def test_hifi_preset(self):
        img = render("dumbbell", 3.0, size=96, preset="hifi", optics=None)
        assert img.shape == (96, 96)

    def test_bad_size(self):
        with pytest.raises(ConfigError, match="size must be an integer >= 32"):
            render("spring", 0.0, size=16)


# --------------------------------------------------------------------------- real frames


def _frame_stats(img: np.ndarray) -> dict[str, float]:
    """Background level and noise (outer 30 px), contrast percentiles, halo size."""
    img = img.astype(np.float64)
    border = np.ones(img.shape, bool)
    border[30:-30, 30:-30] = False
    bg = float(np.median(img[border]))
    noise = float(np.std((img - cv2.GaussianBlur(img, (0, 0), 3))[border]))
    halo = (np.abs(cv2.GaussianBlur(img, (0, 0), 2) - bg) > 6).astype(np.uint8)
    n, _, st, _ = cv2.connectedComponentsWithStats(halo)
    size = float(np.sqrt(st[1:, cv2.CC_STAT_AREA].max())) if n > 1 else 0.0
    return {
        "bg": bg,
        "noise": noise,
        "std": float(img.std()),
        "p1": float(np.percentile(img, 1)),
        "p99": float(np.percentile(img, 99)),
        "halo": size,
    }


#: Allowed ratio simulated / real (medians over frames) for each statistic.
CALIBRATION_FACTORS = {
    "bg": (0.93, 1.07),
    "noise": (0.6, 1.6),
    "std": (0.7, 1.4),
    "p1": (0.5, 2.0),
    "p99": (0.7, 1.4),
    "halo": (0.75, 1.33),
}


def test_statistics_match_real_frames():
    from microdepth.samples import real_frame_paths

    paths = sorted(real_frame_paths())  # the six OTMR frames shipped with the package
    assert len(paths) == 6
    real = [_frame_stats(cv2.imread(str(p))[..., 0]) for p in paths]
    scan = render_scan("spring", [-4.0, -3.0, -2.0, 2.0, 3.0, 4.0], seed=1, size=256)
    sim = [_frame_stats(img) for img in scan.images]
    for key, (lo, hi) in CALIBRATION_FACTORS.items():
        r = float(np.median([s[key] for s in real]))
        s = float(np.median([s[key] for s in sim]))
        assert lo <= s / r <= hi, f"{key}: simulated {s:.2f} vs real {r:.2f}"


# --------------------------------------------------------------------------- dataset + CLI


def _files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


class TestDataset:
    KW: ClassVar[dict[str, object]] = {"robot": "dumbbell", "size": 64, "progress": False}

    def test_layout_labels_and_metadata(self, tmp_path):
        out = tmp_path / "sim"
        summary = simulate_dataset(out, n=5, frames_per_scan=3, seed=2, **self.KW)
        assert summary.n_scans == 2
        names = sorted(p.name for p in out.glob("*.png"))
        assert names == ["s0000_f0000.png", "s0000_f0001.png", "s0000_f0002.png",
                         "s0001_f0000.png", "s0001_f0001.png"]  # fmt: skip
        lines = (out / "labels.txt").read_text().splitlines()
        assert [ln.split()[0] for ln in lines] == names
        assert [int(ln.split()[1]) for ln in lines] == [0, 0, 0, 1, 1]
        depths = [float(ln.split()[-1]) for ln in lines]
        assert all(-8 <= d <= 8 for d in depths) and all(len(ln.split()[-1].split(".")[1]) == 6
                                                          for ln in lines)  # fmt: skip
        meta = json.loads((out / "simulation.json").read_text())
        assert meta["seed"] == 2 and meta["version"] and len(meta["scans"]) == 2
        scan0 = meta["scans"][0]
        for key in ("pose", "optics", "camera", "robot", "depths_um"):
            assert key in scan0
        assert scan0["optics"]["pixel_um"] > 0 and scan0["robot"]["n_particle"] > 1.4
        img = cv2.imread(str(out / names[0]), cv2.IMREAD_UNCHANGED)
        assert img.shape == (64, 64) and img.dtype == np.uint8
        assert not (out / ".simulation-incomplete").exists()

    def test_same_seed_same_bytes(self, tmp_path):
        simulate_dataset(tmp_path / "a", n=3, seed=7, **self.KW)
        simulate_dataset(tmp_path / "b", n=3, seed=7, **self.KW)
        simulate_dataset(tmp_path / "c", n=3, seed=8, **self.KW)
        a, b, c = (_files(tmp_path / k) for k in "abc")
        assert a == b
        assert a["labels.txt"] != c["labels.txt"]

    def test_z_step_piezo_scan(self, tmp_path):
        simulate_dataset(tmp_path / "z", n=4, z_range=(-1, 1), z_step=0.5, **self.KW)
        lines = (tmp_path / "z" / "labels.txt").read_text().splitlines()
        assert [float(ln.split()[-1]) for ln in lines] == [-1.0, -0.5, 0.0, 0.5]

    def test_refuses_foreign_folder(self, tmp_path):
        (tmp_path / "notes.txt").write_text("mine")
        with pytest.raises(InputError, match="--overwrite"):
            simulate_dataset(tmp_path, n=1, **self.KW)
        simulate_dataset(tmp_path, n=1, overwrite=True, **self.KW)
        assert (tmp_path / "notes.txt").read_text() == "mine"
        assert (tmp_path / "simulation.json").exists()

    def test_rewrites_previous_output(self, tmp_path):
        simulate_dataset(tmp_path, n=3, **self.KW)
        simulate_dataset(tmp_path, n=1, **self.KW)
        assert len(list(tmp_path.glob("*.png"))) == 1

    @pytest.mark.parametrize(
        ("kwargs", "message"),
        [
            ({"n": 0}, "n \\(number of frames\\) must be a positive integer"),
            ({"n": 2, "z_range": (3, 3)}, "LO < HI"),
            ({"n": 2, "robot": "blob"}, "valid robots"),
            ({"n": 2, "size": 16}, "size must be an integer >= 32"),
        ],
    )
    def test_bad_arguments(self, tmp_path, kwargs, message):
        kw = {**self.KW, **kwargs}
        with pytest.raises(ConfigError, match=message):
            simulate_dataset(tmp_path / "x", **kw)
        assert not (tmp_path / "x").exists()


@pytest.fixture
def cli_main(monkeypatch):
    """``microdepth.cli.main`` with the simulate command (other commands need not exist)."""
    from microdepth import cli

    assert "_simulate" in cli.COMMANDS
    monkeypatch.setattr(cli, "COMMANDS", ("_simulate",))
    return cli.main


class TestCLI:
    def test_simulate_command(self, tmp_path, capsys, cli_main):
        main = cli_main
        out = tmp_path / "cli"
        args = ["simulate", "--robot", "cross4", "--n", "2", "--out", str(out), "--size", "64",
                "--seed", "4", "--z-range", "-2", "2", "--quiet"]  # fmt: skip
        assert main(args) == 0
        assert (out / "simulation.json").exists() and len(list(out.glob("*.png"))) == 2
        assert "wrote 2 frames" in capsys.readouterr().out

    @pytest.mark.parametrize(
        ("extra", "message"),
        [
            (["--n", "0"], "argument --n: expected an integer >= 1"),
            (["--n", "2", "--z-range", "2", "1"], "LO < HI"),
            (["--n", "2", "--robot", "blob"], "valid robots"),
            (["--n", "2", "--size", "8"], ">= 32"),
        ],
    )
    def test_bad_arguments_one_line(self, tmp_path, capsys, cli_main, extra, message):
        main = cli_main
        try:
            status = main(["simulate", "--out", str(tmp_path / "o"), "--quiet", *extra])
        except SystemExit as exc:  # refused by the option's type: argparse's usage error
            status = exc.code
        assert status == 2
        err = capsys.readouterr().err.strip()
        assert "Traceback" not in err
        last = err.splitlines()[-1]  # after argparse's usage lines, if any
        assert last.startswith("microdepth simulate: error: ") and message in last
