"""``microdepth evaluate``: accuracy and cost of a checkpoint (see `microdepth.evaluate`)."""

from __future__ import annotations

import argparse
import math
import sys

from microdepth import _json
from microdepth.cli._args import (
    Number,
    add_device_option,
    int_at_least,
    nonzero_float,
    positive_int,
)
from microdepth.cli._reference import add_reference_option, load_reference
from microdepth.evaluate import BOUND_DEPTHS, BoundComparison, EvalResult, evaluate, format_ratio
from microdepth.report import evaluation_figures
from microdepth.simulate import Camera

#: Camera gains the bound is computed for, e-/DN: cameras lie between 0.01 and 100.
PHOTONS_PER_DN = Number(integer=False, low=1e-3, high=1e4)


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "evaluate",
        help="MSE, RMSE, MAE, R^2 of a checkpoint, by depth band, with plots",
        description=(
            "Evaluate a checkpoint on its run's test split (default) or on all of --data: "
            "MSE (um^2), RMSE, MAE (um), R^2, errors by depth band, predicted-vs-true and "
            "residual-vs-depth plots; the calibration of sigma (share of true depths inside "
            "the 68 % and 95 % intervals, their mean widths) and the sign error rate overall "
            "and near focus (|z| < 1 um); the RMSE of each depth band beside the Cramer-Rao "
            "bound of the same simulated setup (the dataset's simulation.json, or the simulated "
            "robot nearest to real frames) and their ratio, with rmse_vs_bound.png; --cost adds "
            "params, GFLOPs, throughput and latency."
        ),
    )
    p.add_argument("--checkpoint", required=True, help="run folder or .safetensors file")
    p.add_argument("--data", help="dataset to evaluate on, all frames (default: run's test split)")
    p.add_argument(
        "--z-step",
        type=nonzero_float,
        help="z step (um) of a TIFF z-stack whose metadata gives none",
    )
    p.add_argument("--out", help="folder for plots and evaluation.json (default <run>/eval)")
    p.add_argument(
        "--batch-size", type=positive_int, default=64, help="frames per forward pass (default 64)"
    )
    add_device_option(p)
    p.add_argument(
        "--bands", type=positive_int, default=5, help="number of depth bands (default 5)"
    )
    p.add_argument("--no-plots", action="store_true", help="write no PNG plots")
    p.add_argument("--cost", action="store_true", help="also time throughput and latency")
    p.add_argument(
        "--cost-batch-size",
        type=positive_int,
        default=128,
        help="batch size of the --cost throughput timing (default 128)",
    )
    _add_bound_options(p)
    add_reference_option(
        p,
        help="z-stack reference of the robot (microdepth reference): also refine every frame "
        "against it and report the refined RMSE per band beside the network's and the bound",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def _add_bound_options(p: argparse.ArgumentParser) -> None:
    """``--no-bound``, ``--photons-per-dn`` and ``--bound-depths``."""
    p.add_argument(
        "--no-bound", action="store_true", help="skip the Cramer-Rao bound (it takes seconds)"
    )
    p.add_argument(
        "--photons-per-dn",
        type=PHOTONS_PER_DN,
        default=None,
        help="photo-electrons per gray level of the camera, for the bound, in [0.001, 10000] "
        "(default: the recorded cameras' for simulated data, else the simulator's "
        f"{Camera().gain_e_per_dn:g})",
    )
    p.add_argument(
        "--bound-depths",
        type=int_at_least(2),
        default=BOUND_DEPTHS,
        help=f"about how many depths the bound is computed at (default {BOUND_DEPTHS})",
    )


def fmt(x: float) -> str:
    """``x`` to 4 significant digits, ``-`` for NaN (the commands' tables)."""
    return "-" if isinstance(x, float) and math.isnan(x) else f"{x:.4g}"


def _pct(x: float) -> str:
    return "-" if isinstance(x, float) and math.isnan(x) else f"{100 * x:.1f} %"


def run(args: argparse.Namespace) -> int:
    if args.no_bound and args.photons_per_dn is not None:
        print("note: --photons-per-dn is for the bound; ignored with --no-bound", file=sys.stderr)
    res = evaluate(
        args.checkpoint,
        args.data,
        out_dir=args.out,
        batch_size=args.batch_size,
        device=args.device,
        n_bands=args.bands,
        cost=args.cost,
        cost_batch_size=args.cost_batch_size,
        progress=not args.json,
        z_step_um=args.z_step,
        bound=not args.no_bound,
        photons_per_dn=args.photons_per_dn,
        bound_depths=args.bound_depths,
        reference=load_reference(args),
    )
    if not args.no_plots:
        evaluation_figures(res)
    if args.json:
        print(_json.dumps(res.to_dict()))
        return 0
    _print_accuracy(res)
    _print_uncertainty(res)
    if res.bound is not None:
        print_bound(res.bound)
    if res.refined is not None:
        _print_refined(res)
    if res.cost:
        c = res.cost
        print(
            f"cost: {c['params_m']:.2f} M params, {c['gflops']:.2f} GFLOPs, "
            f"{c['throughput_fps']:.1f} frames/s at batch {c['batch_size']} FP32, "
            f"latency {c['latency_ms']:.2f} ms/frame on {c['device']} ({c['device_name']}, "
            f"{c['threads']} threads)"
        )
    for p in res.plots:
        print(f"plot: {p}")
    return 0


def _print_accuracy(res: EvalResult) -> None:
    """What was evaluated, a warning for labels beyond the trained range, the errors by band."""
    m = res.metrics
    print(f"{res.model} on {res.source}")
    beyond = res.labels_beyond_range()
    if beyond and res.trained_range_um is not None:
        lo, hi = res.trained_range_um
        print(
            f"warning: {beyond} of {m['n']} labels lie beyond the trained range {lo:g} .. "
            f"{hi:g} um by more than a tenth of its width; their errors say little",
            file=sys.stderr,
        )
    print(
        f"MSE {fmt(m['mse'])} um^2  RMSE {fmt(m['rmse'])} um  MAE {fmt(m['mae'])} um  "
        f"R^2 {fmt(m['r2'])}  bias {fmt(m['bias'])} um  n={m['n']}"
    )


def _print_uncertainty(res: EvalResult) -> None:
    """Where sigma comes from, its calibration, the sign errors, then the errors by band."""
    u = res.uncertainty
    src = res.sigma_source
    scale, split = src.get("scale", 1.0), src.get("split", "val")
    how = {
        "residual": "validation RMSE, one value for every frame",
        "model": f"the model's own, x {scale:.3g} fitted on the {split} split",
    }.get(str(src.get("kind")), str(src.get("kind")))
    print(f"sigma: {how} (head {src.get('head')}, {src.get('ensemble')} member(s))")
    if u.get("n_sigma"):
        print(
            f"calibration: {_pct(u['coverage_68'])} of true depths inside the 68 % interval "
            f"(mean width {fmt(u['mean_width_68_um'])} um), {_pct(u['coverage_95'])} inside the "
            f"95 % interval (mean width {fmt(u['mean_width_95_um'])} um); z RMS "
            f"{fmt(u['z_rms'])}, NLL {fmt(u['nll'])}"
        )
    else:
        print("calibration: no sigma for these frames")
    print(
        f"sign error: {_pct(u['sign_error_rate'])} of {u['n_signed']} frames overall, "
        f"{_pct(u['sign_error_rate_near_focus'])} of {u['n_near_focus']} near focus "
        f"(|z| < {u['near_focus_um']:g} um)"
    )
    print("depth band (um)        n        MSE        MAE       bias")
    for b in res.bands:
        band = f"{b['lo_um']:8.3f} .. {b['hi_um']:8.3f}"
        print(f"{band}  {b['n']:5d} {fmt(b['mse']):>10} {fmt(b['mae']):>10} {fmt(b['bias']):>10}")


def _nm(x: float) -> str:
    return "-" if not math.isfinite(x) else f"{1e3 * x:.3g}"


def _print_refined(res: EvalResult) -> None:
    """The refined depths' RMSE per band beside the network's (and the bound, when computed)."""
    r = res.refined
    assert r is not None
    print(
        f"refined against the reference: {int(r.refined.sum())} of {r.refined.size} frames "
        f"matched; RMSE {fmt(r.metrics['rmse'])} um (network {fmt(res.metrics['rmse'])} um)"
    )
    bound = {(b.lo_um, b.hi_um): b for b in r.bound_bands or ()}
    print("depth band (um)        n  network RMSE  refined RMSE  refined/bound")
    for net, ref in zip(res.bands, r.bands, strict=True):
        row = bound.get((ref["lo_um"], ref["hi_um"]))
        ratio = format_ratio(row.ratio) if row is not None else "-"
        print(
            f"{ref['lo_um']:8.3f} .. {ref['hi_um']:8.3f}  {ref['n']:5d} "
            f"{fmt(math.sqrt(net['mse'])):>13} {fmt(math.sqrt(ref['mse'])):>13} {ratio:>14}"
        )


def print_bound(comparison: BoundComparison) -> None:
    """The RMSE per depth band beside the bound, one row per band."""
    s = comparison.bound.settings
    print(comparison.label)
    print(
        f"Cramer-Rao bound at the {s.image_size} px network input "
        f"({'ROI ' + str(s.roi_size) + ' px' if s.crop else 'whole frame'}), "
        f"{s.photons_per_pixel:.3g} photons per background pixel:"
    )
    print("depth band (um)        n  RMSE (um)  bound known (nm)  bound unknown (nm)  RMSE/bound")
    for b in comparison.bands:
        band = f"{b.lo_um:8.3f} .. {b.hi_um:8.3f}"
        ratio = format_ratio(b.ratio)
        print(
            f"{band}  {b.n:5d} {fmt(b.rmse_um):>10} {_nm(b.bound_known_um):>17} "
            f"{_nm(b.bound_full_um):>19} {ratio:>11}"
        )
    full = [b.full_res_full_um for b in comparison.bands if math.isfinite(b.full_res_full_um)]
    if full:
        print(
            f"at full resolution ({s.size} px), pose unknown: {_nm(min(full))}-{_nm(max(full))} nm"
        )
