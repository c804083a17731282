"""Matplotlib figures and the CSV files beside them."""

from __future__ import annotations

import csv
import io
import math
import os
import sys
import time

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.ticker as mticker  # noqa: E402
import numpy as np  # noqa: E402

from . import _kinematics as kin  # noqa: E402
from . import study  # noqa: E402
from ._files import save_figure, write_text  # noqa: E402
from ._programs import jit  # noqa: E402
from ._report import study_summary  # noqa: E402


def _write_csv(path, columns: dict, digits: int = 12) -> None:
    """Columns of numbers to CSV, ``digits`` significant digits (12: far below any plotted
    difference, and stable against last-bit differences between machines)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    names = list(columns)
    w.writerow(names)
    for row in zip(*(columns[n] for n in names)):
        w.writerow([f"{float(x):.{digits}g}" for x in row])
    write_text(path, buf.getvalue())


def fig3(out, acc) -> list:
    """Error per sample of the two accuracy tests, log scale; exact zeros marked on the axis."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    fig.subplots_adjust(left=0.075, right=0.99, bottom=0.12, top=0.92, wspace=0.22)
    for ax, key, title in (
        (axes[0], "a", "(a) extended IDS vs closed-form ideal IDS"),
        (axes[1], "b", "(b) IDS input vs FDS output"),
    ):
        err = np.asarray(acc[key])
        n = np.arange(len(err))
        zero = err == 0
        ax.semilogy(n[~zero], err[~zero], ".", ms=3, label=f"{np.sum(~zero)} samples")
        if zero.any():  # log axes cannot show 0: a marker on the bottom axis, counted in the legend
            ax.plot(
                n[zero],
                np.zeros(zero.sum()),
                "v",
                ms=4,
                color="C2",
                clip_on=False,
                transform=ax.get_xaxis_transform(),
                label=f"{zero.sum()} exact zeros (on the axis)",
            )
        ax.axhline(np.mean(err), color="C3", lw=1, label=f"mean {np.mean(err):.2e} m")
        ax.set_xlabel("sample")
        ax.set_ylabel("sum of spherical joint errors (m)")
        ax.set_title(title)
        ax.legend(fontsize=8)
    png, csv_path = os.path.join(out, "fig3_accuracy.png"), os.path.join(out, "fig3_accuracy.csv")
    save_figure(fig, png, dpi=120)
    _write_csv(
        csv_path,
        {
            "z_m": acc["task"][:, 0],
            "psi_rad": acc["task"][:, 1],
            "theta_rad": acc["task"][:, 2],
            "error_a_m": acc["a"],
            "error_b_m": acc["b"],
        },
    )
    return [png, csv_path]


def _sweep_figure(path_png, path_csv, title, items, missing="") -> None:
    """Curves (top) and autodiff slopes (bottom); angles left, lengths right. The first-order
    prediction is drawn as open circles on every tenth point, over its curve."""
    # Fixed margins: a constrained layout measured every tick label again, half of the time spent
    # writing the study's figures.
    fig, axes = plt.subplots(2, 2, figsize=(12, 7.5), sharex="col")
    fig.subplots_adjust(left=0.065, right=0.99, bottom=0.07, top=0.9, wspace=0.17, hspace=0.06)
    cols: dict = {}
    for sw, v in items:
        col = 1 if sw.is_length else 0
        x = v["values"] * 1e3 if sw.is_length else np.degrees(v["values"])
        per = 1.0 if sw.is_length else math.pi / 180.0  # slope per mm or per deg
        (line,) = axes[0, col].plot(x, v["metric"] * 1e3, label=sw.name)
        every = max(1, len(x) // 20)
        axes[0, col].plot(x[::every], v["prediction"][::every] * 1e3, "o", mfc="none", ms=4, mew=0.8, color=line.get_color())
        axes[1, col].plot(x, v["slope"] * 1e3 * (1e-3 if sw.is_length else per), color=line.get_color(), label=sw.name)
        unit = "mm" if sw.is_length else "deg"
        cols.setdefault(f"{sw.name}_error_{unit}", x)
        cols[f"{sw.name}_metric_m"] = v["metric"]
        cols[f"{sw.name}_slope_m_per_{'m' if sw.is_length else 'rad'}"] = v["slope"]
        cols[f"{sw.name}_first_order_m"] = v["prediction"]
    for col, unit in ((0, "deg"), (1, "mm")):
        axes[0, col].set_ylabel("sum of spherical joint displacements (mm)")
        axes[1, col].set_ylabel(f"slope (mm per {unit})")
        axes[1, col].set_xlabel(f"swept error ({unit})")
        if axes[0, col].lines:
            axes[0, col].legend(fontsize=8, ncol=2)
        elif missing:
            for ax in axes[:, col]:
                ax.set_yticks([])
                ax.text(0.5, 0.5, missing, ha="center", va="center", transform=ax.transAxes, fontsize=9, color="0.3")
        axes[0, col].grid(alpha=0.3)
        axes[1, col].grid(alpha=0.3)
    axes[0, 0].set_title("angular errors (circles: first-order prediction)")
    axes[0, 1].set_title("length errors (circles: first-order prediction)")
    fig.suptitle(title)
    save_figure(fig, path_png)
    # Slopes in SI (m per rad or m per m); errors in deg or mm as plotted.
    _write_csv(path_csv, cols)


def fig5a(out, case2) -> str:
    """3D drawing of the manipulator in the Case 2 configuration (``case2``: the study's
    solution there, ``pose`` and ``joints``); returns the path written."""
    from ._geometry import paper_case2

    g = paper_case2()
    a = np.asarray(case2["joints"])
    b, axis = (np.asarray(x) for x in _base_and_axes(g))
    fig = plt.figure(figsize=(7, 6.5), constrained_layout=True)
    ax = fig.add_subplot(projection="3d")
    t = np.linspace(0, 2 * np.pi, 100)
    ax.plot(np.cos(t), np.sin(t), 0 * t, color="0.7", lw=0.8)
    ax.plot(*np.vstack([b, b[:1]]).T, color="k", lw=2, label="base (B_i)")
    ax.plot(*np.vstack([a, a[:1]]).T, color="C0", lw=2, label="platform (A_i)")
    for i in range(3):
        ax.plot(*np.stack([b[i], a[i]]).T, color="C1", lw=3, label="legs" if i == 0 else None)
        ends = np.stack([b[i] - 0.25 * axis[i], b[i] + 0.25 * axis[i]])
        ax.plot(*ends.T, color="C2", lw=2, label="revolute axes" if i == 0 else None)
        ax.text(*a[i], f" A{i + 1}")
        ax.text(*b[i], f" B{i + 1}")
    p = np.asarray(case2["pose"])
    ax.scatter(*p[:3], color="C0")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.set_box_aspect((2, 2, 2))
    ax.set_zlim(0, 2.2)
    ax.set_title(
        "Case 2: q = (1.778, 2.159, 1.956) m, paper's error set\n"
        f"pose x={p[0] * 1e3:.1f} mm, y={p[1] * 1e3:.1f} mm, z={p[2]:.4f} m, "
        f"psi={math.degrees(p[3]):.2f}, theta={math.degrees(p[4]):.2f}, phi={math.degrees(p[5]):.2f} deg",
        fontsize=9,
    )
    ax.legend(loc="upper left", fontsize=8)
    path = os.path.join(out, "fig5a_case2_configuration.png")
    save_figure(fig, path)
    return path


@jit
def _base_and_axes(geometry):
    """The base points ``B_i`` and the revolute axes ``(3, 3)`` of one geometry."""
    return kin.base_points(geometry), kin.revolute_frames(geometry)[:, :, 2]


def write_study(out, acc, curves, conclusions, case2) -> list:
    """All figures and CSVs of the study and ``summary.md``; returns the paths written."""
    files = fig3(out, acc)
    missing = (
        "not swept: the paper's Case 2 gives branch 1\nno "
        + ", ".join(study.CASE2_NOT_SWEPT)
        + " errors (N/A in its error table)"
    )
    for case, stem, what in ((1, "fig4_case1", "Case 1 (no errors)"), (2, "fig6_case2", "Case 2 (with errors)")):
        for b in range(3):
            items = [(sw, v) for sw, v in curves.items() if sw.case == case and sw.branch == b]
            png, csv_path = (os.path.join(out, f"{stem}_branch{b + 1}.{ext}") for ext in ("png", "csv"))
            _sweep_figure(
                png,
                csv_path,
                f"{what}: branch {b + 1} parameter variation",
                items,
                missing=missing if case == 2 and b == 0 else "",
            )
            files += [png, csv_path]
    files.append(fig5a(out, case2))
    summary = os.path.join(out, "summary.md")
    write_text(summary, study_summary(acc, curves, conclusions))
    return files + [summary]


def run_study(out: str = "figures", quick: bool = False, verbose: bool = True) -> dict:
    """The paper's study (:func:`rpsjax.study.compute`) with its figures, CSVs and
    ``summary.md`` written into ``out``. The files hold no timings: a rerun on the same
    machine rewrites them byte for byte. Adds ``files`` (the paths written) to the result."""
    os.makedirs(out, exist_ok=True)
    res = study.compute(quick=quick, verbose=verbose)
    t0 = time.perf_counter()
    res["files"] = write_study(out, res["accuracy"], res["curves"], res["conclusions"], res["case2"])
    res["seconds"]["files"] = time.perf_counter() - t0
    if verbose:
        total = sum(res["seconds"].values())
        print(
            f"rpsjax study: wrote {len(res['files'])} files in {res['seconds']['files']:.1f} s ({total:.1f} s in all):",
            file=sys.stderr,
        )
        for f in res["files"]:
            print(f"  {f}", file=sys.stderr)
    return res


# ---------------------------------------------------------------------------- Monte Carlo


def _picked_configurations(result, limit=5):
    """Up to ``limit`` configurations spanning the joint-error p95 range (best to worst)."""
    p95 = result.percentiles[2, :, -1]
    ok = np.flatnonzero(np.isfinite(p95))
    if len(ok) <= limit:
        return ok
    order = ok[np.argsort(p95[ok])]
    return order[np.unique(np.linspace(0, len(order) - 1, limit).round().astype(int))]


def _config_label(result, c):
    if result.task is not None:
        z, psi, theta = result.task[c]
        return f"z={z:.3f} m, psi={math.degrees(psi):.1f}, theta={math.degrees(theta):.1f} deg"
    return "q=(" + ", ".join(f"{v:.3f}" for v in result.x[c]) + ") m"


def montecarlo_histograms(result, path) -> None:
    """Distributions of the platform-centre and joint errors (log bins), p95 marked."""
    from ._monte_carlo import BINS_PER_DECADE, QUANTITIES, bin_edges

    merge = BINS_PER_DECADE // 10  # plot 10 bins per decade
    edges = bin_edges()[::merge] * 1e3
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2), constrained_layout=True)
    for ax, qname, title in (
        (axes[0], "position", "platform centre |d(x, y, z)|"),
        (axes[1], "joints", "joint metric sum_i |d A_i|"),
    ):
        qi = QUANTITIES.index(qname)
        for c in _picked_configurations(result):
            h = result.hist[c, qi].reshape(-1, merge).sum(-1) / max(result.count[c], 1)
            line = ax.stairs(h, edges, label=_config_label(result, c))
            ax.axvline(result.percentiles[2, c, qi] * 1e3, color=line.get_edgecolor(), ls="--", lw=0.8)
        nz = np.flatnonzero(result.hist[:, qi].sum(0))
        if len(nz):
            lo, hi = bin_edges()[nz[0]] * 1e3, bin_edges()[nz[-1] + 1] * 1e3
            ax.set_xlim(lo / 2, hi * 2)
        ax.set_xscale("log")
        ax.set_xlabel(f"{title} (mm); dashed: 95th percentile")
        ax.set_ylabel("fraction of samples per bin (10 per decade)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    shown = len(_picked_configurations(result))
    which = (
        f"{shown} of {len(result.x)} configurations, from the lowest to the highest 95th percentile of the joint metric"
        if shown < len(result.x)
        else f"all {shown} configurations"
    )
    fig.suptitle(
        f"Monte Carlo error distribution: {result.samples:,} sampled error sets ({result.kind.upper()}); {which}", fontsize=10
    )
    save_figure(fig, path)


def percentile_map(result, axes, path, title=None) -> None:
    """95th percentile of the joint metric over a workspace grid: one (theta, psi) panel per z."""
    from ._monte_carlo import QUANTITIES

    z, psi, theta = axes
    p95 = result.percentiles[2, :, QUANTITIES.index("joints")].reshape(len(z), len(psi), len(theta)) * 1e3
    picks = np.unique(np.linspace(0, len(z) - 1, min(len(z), 4)).round().astype(int))
    fig, axs = plt.subplots(1, len(picks), figsize=(4.2 * len(picks) + 1, 3.8), constrained_layout=True, squeeze=False)
    finite = p95[np.isfinite(p95)]
    vmin, vmax = (finite.min(), finite.max()) if finite.size else (0, 1)
    for ax, k in zip(axs[0], picks):

        def edges(v):
            v = np.degrees(v)
            if len(v) == 1:
                return np.array([v[0] - 0.5, v[0] + 0.5])
            mid = (v[1:] + v[:-1]) / 2
            return np.concatenate([[2 * v[0] - mid[0]], mid, [2 * v[-1] - mid[-1]]])

        im = ax.pcolormesh(edges(theta), edges(psi), np.ma.masked_invalid(p95[k]), vmin=vmin, vmax=vmax, cmap="viridis")
        ax.set_title(f"z = {z[k]:.3f} m")
        ax.set_xlabel("theta (deg)")
        ax.set_ylabel("psi (deg)")
    fig.colorbar(im, ax=axs[0].tolist(), label="95th percentile of sum_i |d A_i| (mm)")
    fig.suptitle(
        (title or f"Joint error over the workspace, {result.samples:,} samples per point") + "; white: no nominal solution"
    )
    save_figure(fig, path)


def linear_gap(scales, results, path) -> None:
    """Sampled std over the first-order std, and |mean| over the first-order std, vs tolerance scale."""
    from ._monte_carlo import COMPONENTS

    scales = np.asarray(scales, float)
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2), constrained_layout=True)
    groups = [(n, [i]) for i, n in enumerate(COMPONENTS[:6])] + [("joints (median of 9)", list(range(6, 15)))]
    for name, idx in groups:
        ratio = [np.nanmedian((r.std / r.linear_std)[:, idx]) for r in results]
        bias = [np.nanmedian((np.abs(r.mean) / r.linear_std)[:, idx]) for r in results]
        (line,) = axes[0].plot(scales, ratio, "o-", label=name)
        axes[1].plot(scales, bias, "o-", color=line.get_color(), label=name)
    n = results[0].samples
    axes[0].axhline(1.0, color="k", lw=0.8)
    axes[0].axhspan(1 - 3 / math.sqrt(2 * n), 1 + 3 / math.sqrt(2 * n), color="0.85", label="3 sigma sampling band of a std")
    axes[1].axhline(
        3 / math.sqrt(n),
        color="k",
        lw=0.8,
        ls="--",
        label="dashed: 3 sigma sampling error of a mean\n(a mean below it is zero within sampling)",
    )
    for ax, label in ((axes[0], "sampled std / first-order std"), (axes[1], "|sampled mean| / first-order std")):
        ax.set_xscale("log")
        ax.set_xlabel("tolerance scale (x the spec)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[1].set_yscale("log")
    axes[0].legend(fontsize=7)
    axes[1].legend(fontsize=7)
    fig.suptitle(f"Linearised covariance against Monte Carlo: medians over configurations, {n:,} samples per scale")
    save_figure(fig, path)


def worst_case_ratio(rows, path) -> None:
    """Nonlinear and first-order worst cases as the tolerance box shrinks (``rows`` from
    ``rpsjax tolerance --shrink``)."""
    f = np.array([r["factor"] for r in rows])
    first = np.array([r["first_order_m"] for r in rows]) * 1e3
    nonlin = np.array([r["nonlinear_m"] for r in rows]) * 1e3
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
    axes[0].loglog(f, first, "o-", label="first-order worst case (linearised metric)")
    axes[0].loglog(f, nonlin, "s--", label="nonlinear (projected Adam)")
    axes[0].set_ylabel("worst joint metric sum_i |d A_i| (mm)")
    axes[0].legend()
    axes[1].semilogx(f, nonlin / first, "o-")
    axes[1].axhline(1.0, color="k", lw=0.8)
    axes[1].set_ylabel("nonlinear / first-order")
    axes[1].yaxis.set_major_formatter(mticker.ScalarFormatter(useOffset=False))  # ratios near 1, written out
    for ax in axes:
        ax.set_xlabel("tolerance box scale (x the spec)")
        ax.grid(alpha=0.3, which="both")
    fig.suptitle(
        "Worst case within the tolerance box: the first-order value is not a bound,\n"
        "the nonlinear worst case exceeds it by a fraction that shrinks with the box",
        fontsize=10,
    )
    save_figure(fig, path)


# ---------------------------------------------------------------------------- calibration


def calibration_residuals(result, path, index=None) -> None:
    """Residual per measurement before and after a calibration (position mm, angle mrad)."""
    pick = (lambda a: np.asarray(a)) if index is None else (lambda a: np.asarray(a)[index])  # noqa: E731
    before, after, ok = pick(result.residuals_before), pick(result.residuals), pick(result.reachable)
    pose = before.shape[-1] == 6
    n = np.arange(1, len(before) + 1)
    panels = [("position", slice(0, 3) if pose else slice(None), 1e3, "mm")] + (
        [("angle", slice(3, 6), 1e3, "mrad")] if pose else []
    )
    fig, axes = plt.subplots(1, len(panels), figsize=(5.5 * len(panels), 3.8), constrained_layout=True, squeeze=False)
    for ax, (what, sl, f, unit) in zip(axes[0], panels):
        for data, label, style in ((before, "before", "o"), (after, "after", "s")):
            comp = data[:, sl].reshape(len(data), -1) * f
            norm = np.linalg.norm(comp, axis=-1)
            ax.semilogy(
                n[ok],
                np.maximum(norm[ok], 1e-12),
                style,
                ms=4,
                label=f"{label} (RMS per component {np.sqrt(np.mean(comp[ok] ** 2)):.3g} {unit}, as in the report)",
            )
        if (~ok).any():
            ax.plot(n[~ok], np.full((~ok).sum(), ax.get_ylim()[0]), "x", color="C3", label="unreachable (not used)")
        out = pick(result.outliers)
        if out.any():
            ax.plot(
                n[out],
                np.linalg.norm(after[out][:, sl].reshape(out.sum(), -1), axis=-1) * f,
                "o",
                mfc="none",
                ms=10,
                color="C3",
                label="outlier",
            )
        ax.set_xlabel("measurement (data row, from 1)")
        ax.set_ylabel(f"|{what} residual| ({unit})")
        ax.set_title(f"{what}: model minus measurement")
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.16))
        ax.grid(alpha=0.3)
    save_figure(fig, path)


#: Singular values above the rank threshold but below this fraction of the largest are marked weak.
WEAK_RTOL = 1e-3


def singular_values(ident, path) -> None:
    """Singular value spectrum of the scaled identification Jacobian, with the rank threshold."""
    s = np.asarray(ident.singular_values)
    fig, ax = plt.subplots(figsize=(7, 3.8), constrained_layout=True)
    k = np.arange(1, len(s) + 1)
    strong = s[: ident.rank] >= WEAK_RTOL * s[0]
    ax.semilogy(k[: ident.rank][strong], s[: ident.rank][strong], "o", label=f"identifiable ({int(strong.sum())})")
    if (~strong).any():
        ax.semilogy(
            k[: ident.rank][~strong],
            s[: ident.rank][~strong],
            "o",
            mfc="none",
            color="C1",
            label=f"weakly identifiable ({int((~strong).sum())}; below {WEAK_RTOL:g} x largest: "
            "fitted to noise without a prior or planned configurations)",
        )
    rest = s[ident.rank :]
    floor = 1e-3 * ident.threshold * s[0]
    ax.semilogy(
        k[ident.rank :],
        np.maximum(rest, floor),
        "x",
        color="C3",
        label=f"not identifiable ({len(rest)}; below the rank threshold"
        + (f", exact zeros drawn at {floor:.0e})" if np.any(rest < floor) else ")"),
    )
    ax.axhline(ident.threshold * s[0], color="0.5", ls="--", lw=1, label=f"rank threshold {ident.threshold:g} x largest")
    ax.set_xlabel("index")
    ax.set_ylabel("singular value (scaled units)")
    ax.set_title(f"identification Jacobian, angles scaled by {ident.length:g} m/rad")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    save_figure(fig, path)


def calibration_accuracy(axes, before, after, path, title="") -> None:
    """Maps of a model's prediction error over a (psi, theta) grid before and after a calibration.

    ``axes``: (psi, theta) grid values (rad); ``before``/``after``: dicts with ``position`` (m) and
    ``angle`` (rad) arrays of shape ``(len(psi), len(theta))``.
    """
    psi, theta = (np.degrees(a) for a in axes)
    fig, axs = plt.subplots(2, 2, figsize=(10, 8), constrained_layout=True)
    for row, (key, f, unit) in enumerate((("position", 1e3, "mm"), ("angle", 1e3, "mrad"))):
        lo = max(min(np.nanmin(before[key]), np.nanmin(after[key])) * f, 1e-9)
        hi = max(np.nanmax(before[key]), np.nanmax(after[key])) * f
        norm = matplotlib.colors.LogNorm(vmin=lo, vmax=hi)
        for col, (data, label) in enumerate(((before, "nominal model"), (after, "calibrated model"))):
            ax = axs[row, col]
            im = ax.pcolormesh(theta, psi, data[key] * f, norm=norm, shading="nearest", cmap="viridis")
            ax.set_xlabel("theta (deg)")
            ax.set_ylabel("psi (deg)")
            ax.set_title(f"{label}: {key} error, max {np.nanmax(data[key]) * f:.3g} {unit}")
        fig.colorbar(im, ax=axs[row, :], label=f"{key} error ({unit}, log scale)")
    fig.suptitle(title, fontsize=10)
    save_figure(fig, path)


def assembly_modes(asm, q, geometry, path, title="") -> None:
    """The manipulator drawn in every assembly mode of one leg-length set, one small 3-D panel
    per mode, the working mode marked. ``asm``: Assemblies of one problem (batch shape ``()``)."""
    count = int(asm.count)
    b = np.asarray(kin.base_points(geometry))
    cols = 4
    rows = max(1, math.ceil(count / cols))
    fig = plt.figure(figsize=(3.0 * cols, 3.0 * rows + 0.6), constrained_layout=True)
    t = np.linspace(0, 2 * np.pi, 60)
    for m in range(count):
        pose = np.asarray(asm.pose[m])
        a = np.asarray(kin.spherical_joints(pose, geometry))
        ax = fig.add_subplot(rows, cols, m + 1, projection="3d")
        ax.plot(np.cos(t), np.sin(t), 0 * t, color="0.8", lw=0.6)
        ax.plot(*np.vstack([b, b[:1]]).T, color="k", lw=1.5)
        working = int(asm.working) == m
        ax.plot(*np.vstack([a, a[:1]]).T, color="C3" if working else "C0", lw=2)
        for i in range(3):
            ax.plot(*np.stack([b[i], a[i]]).T, color="C1", lw=2)
        ax.set_xlim(-1.2, 1.2)
        ax.set_ylim(-1.2, 1.2)
        ax.set_zlim(-2.2, 2.2)
        ax.set_box_aspect((1, 1, 1.8))
        ax.tick_params(labelsize=6)
        label = f"mode {m}: z = {pose[2]:.3f} m" + ("\nworking mode (rpsjax.fds)" if working else "")
        if bool(asm.near_double[m]):
            label += "\nnear-double"
        ax.set_title(label, fontsize=8, color="C3" if working else "k")
    fig.suptitle(
        title
        or f"All {count} assembly modes for q = ({', '.join(f'{x:.3f}' for x in np.asarray(q))}) m "
        "(base black, platform blue, working mode red; metres)",
        fontsize=10,
    )
    save_figure(fig, path)


def calibration_study_errors(result, path) -> None:
    """After calibration, per validation configuration: the median, 95th percentile and maximum
    of the position error and of the joint metric, with the first-order 95th percentile of the
    position error beside them."""
    from ._calibration import QUANTITIES

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2), constrained_layout=True)
    v = np.arange(len(result.validation))
    for ax, qname, title in (
        (axes[0], "position", "position error |d(x, y, z)| of the measured frame in {W}"),
        (axes[1], "joints", "joint metric sum_i |d A_i| in {W}"),
    ):
        qi = QUANTITIES.index(qname)
        order = np.argsort(result.percentiles[2, :, qi])
        for k, (label, style) in ((0, ("median", "o")), (2, ("95th percentile", "s"))):
            ax.plot(v, result.percentiles[k, order, qi] * 1e6, style, ms=3, label=label)
        ax.plot(v, result.max[order, qi] * 1e6, "^", ms=3, label="maximum")
        if qname == "position":
            # |d| of a normal 3-vector with the first-order covariance: its 95th percentile by sampling.
            z = np.random.default_rng(0).normal(size=(4000, 3))
            lin = result.linear_cov[order, :3, :3]
            chol = np.linalg.cholesky(lin + 1e-30 * np.eye(3))
            p95 = np.percentile(np.linalg.norm(np.einsum("vij,sj->vsi", chol, z), axis=-1), 95, axis=1)
            ax.plot(v, p95 * 1e6, "k_", ms=8, label="first-order 95th percentile")
        ax.set_yscale("log")
        ax.set_xlabel("validation configuration (sorted by 95th percentile)")
        ax.set_ylabel("error (um)")
        ax.set_title(title, fontsize=9)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    fig.suptitle(f"Accuracy of the calibrated model: {result.used:,} simulated calibrations", fontsize=10)
    save_figure(fig, path)


def workspace_slices(w, path, heights: int = 4, study=None) -> None:
    """psi-theta slices of a workspace at up to ``heights`` heights: the binding limit coloured
    (white: unreachable), the loci where either inverse condition number falls to the threshold
    (red contours), the connected singularity-free region outlined (black), and with a
    :class:`rpsjax.WorkspaceStudy` the region its share of the sampled machines reach (blue, dashed)."""
    nz, npsi, nth = w.shape
    picks = np.unique(np.linspace(0, nz - 1, min(heights, nz)).round().astype(int))
    names = w.limits.names
    fig, axes = plt.subplots(1, len(picks), figsize=(4.2 * len(picks), 4.2), squeeze=False, constrained_layout=True)
    tab20 = matplotlib.colormaps["tab20"].colors  # type: ignore[attr-defined]  # (a ListedColormap)
    colours = [c for i, c in enumerate(tab20) if i not in (14, 15)]  # no greys
    cmap = matplotlib.colors.ListedColormap((colours * 2)[: max(len(names), 1)])
    extent = np.degrees([w.axes[2][0], w.axes[2][-1], w.axes[1][0], w.axes[1][-1]])
    shape = (nz, npsi, nth)
    binding = np.asarray(w.limits.binding).reshape(shape).astype(float)
    binding[~w.reachable.reshape(shape)] = np.nan
    th, ps = np.meshgrid(np.degrees(w.axes[2]), np.degrees(w.axes[1]))
    for ax, k in zip(axes[0], picks):
        ax.set_facecolor("white")
        im = ax.imshow(
            binding[k],
            origin="lower",
            extent=extent,
            aspect="auto",
            cmap=cmap,
            vmin=-0.5,
            vmax=len(names) - 0.5,
            interpolation="nearest",
        )
        for field, style in ((w.inverse, "-"), (w.direct, "--")):
            data = field.reshape(shape)[k]
            if np.nanmin(data) < w.threshold < np.nanmax(data):
                ax.contour(th, ps, data, levels=[w.threshold], colors="r", linestyles=style, linewidths=1.2)
        if w.connected.reshape(shape)[k].any():
            ax.contour(th, ps, w.connected.reshape(shape)[k].astype(float), levels=[0.5], colors="k", linewidths=1.5)
        if study is not None and study.reached.reshape(shape)[k].any():
            ax.contour(
                th, ps, study.reached.reshape(shape)[k].astype(float), levels=[0.5], colors="b", linestyles="--", linewidths=1.5
            )
        ax.set_title(f"z = {w.axes[0][k]:.3f} m")
        ax.set_xlabel("theta (deg)")
        ax.set_ylabel("psi (deg)")
    if names:
        bar = fig.colorbar(im, ax=axes[0].tolist(), ticks=range(len(names)))
        bar.ax.set_yticklabels(names, fontsize=7)
        bar.set_label("binding limit (white: not reachable)")
    fig.suptitle(
        f"Workspace: the binding limit; red: inverse condition number {w.threshold:g} (solid: IDS, dashed: "
        "direct); black: the singularity-free region connected to the home point"
        + ("" if study is None else f"; blue dashed: reached by {100 * study.p:g} % of {study.samples} sampled machines"),
        fontsize=9,
    )
    save_figure(fig, path)
