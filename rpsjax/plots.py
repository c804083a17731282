"""Matplotlib figures and the CSV files beside them."""

from __future__ import annotations

import csv
import io
import math
import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from . import kinematics as kin  # noqa: E402


def _write_csv(path, columns: dict) -> None:
    from .cli import write_atomic

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    names = list(columns)
    w.writerow(names)
    for row in zip(*(columns[n] for n in names)):
        w.writerow([repr(float(x)) for x in row])
    write_atomic(path, buf.getvalue())


def fig3(out, acc) -> None:
    """Error per sample of the two accuracy tests, log scale."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
    for ax, key, title in ((axes[0], "a", "(a) extended IDS vs closed-form ideal IDS"),
                           (axes[1], "b", "(b) IDS input vs FDS output")):
        err = np.maximum(acc[key], 1e-18)
        ax.semilogy(np.arange(len(err)), err, ".", ms=3)
        ax.axhline(np.mean(acc[key]), color="C3", lw=1, label=f"mean {np.mean(acc[key]):.2e} m")
        ax.set_xlabel("sample")
        ax.set_ylabel("sum of spherical joint errors (m)")
        ax.set_title(title)
        ax.legend()
    fig.savefig(os.path.join(out, "fig3_accuracy.png"), dpi=120)
    plt.close(fig)
    _write_csv(os.path.join(out, "fig3_accuracy.csv"), {
        "z": acc["task"][:, 0], "psi": acc["task"][:, 1], "theta": acc["task"][:, 2],
        "error_a": acc["a"], "error_b": acc["b"],
    })


def _sweep_figure(path_png, path_csv, title, items) -> None:
    """Curves (top) and autodiff slopes (bottom); angles left, lengths right."""
    fig, axes = plt.subplots(2, 2, figsize=(12, 7.5), sharex="col", constrained_layout=True)
    cols = {}
    for sw, v in items:
        col = 1 if sw.is_length else 0
        x = v["values"] * 1e3 if sw.is_length else np.degrees(v["values"])
        per = 1.0 if sw.is_length else math.pi / 180.0  # slope per mm or per deg
        line, = axes[0, col].plot(x, v["metric"] * 1e3, label=sw.name)
        axes[0, col].plot(x, v["prediction"] * 1e3, ls=":", color=line.get_color(), lw=1)
        axes[1, col].plot(x, v["slope"] * 1e3 * (1e-3 if sw.is_length else per), color=line.get_color(), label=sw.name)
        cols.setdefault(f"{sw.name}_value", x)
        cols[f"{sw.name}_metric_m"] = v["metric"]
        cols[f"{sw.name}_slope"] = v["slope"]
        cols[f"{sw.name}_first_order_m"] = v["prediction"]
    for col, unit in ((0, "deg"), (1, "mm")):
        axes[0, col].set_ylabel("sum of spherical joint displacements (mm)")
        axes[1, col].set_ylabel(f"slope (mm per {unit})")
        axes[1, col].set_xlabel(f"swept error ({unit})")
        if axes[0, col].lines:
            axes[0, col].legend(fontsize=8, ncol=2)
        axes[0, col].grid(alpha=0.3)
        axes[1, col].grid(alpha=0.3)
    axes[0, 0].set_title("angular errors (dotted: first-order prediction)")
    axes[0, 1].set_title("length errors (dotted: first-order prediction)")
    fig.suptitle(title)
    fig.savefig(path_png, dpi=110)
    plt.close(fig)
    # Slopes in SI (m per rad or m per m); values in deg or mm as plotted.
    _write_csv(path_csv, cols)


def fig5a(out, curves=None) -> None:
    """3D drawing of the manipulator in the Case 2 configuration."""
    import jax.numpy as jnp

    from .geometry import paper_case2
    from .solve import fds
    from .study import CASE2_Q

    g = paper_case2()
    sol = fds(jnp.asarray(CASE2_Q), g)
    a = np.asarray(kin.spherical_joints(sol.pose, g))
    b = np.asarray(kin.base_points(g))
    axis = np.asarray(kin.revolute_frames(g))[:, :, 2]  # revolute axes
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
    p = np.asarray(sol.pose)
    ax.scatter(*p[:3], color="C0")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.set_box_aspect((2, 2, 2))
    ax.set_zlim(0, 2.2)
    ax.set_title("Case 2: q = (1.778, 2.159, 1.956) m, paper's error set\n"
                 f"pose x={p[0]*1e3:.1f} mm, y={p[1]*1e3:.1f} mm, z={p[2]:.4f} m, "
                 f"psi={math.degrees(p[3]):.2f}, theta={math.degrees(p[4]):.2f}, phi={math.degrees(p[5]):.2f} deg", fontsize=9)
    ax.legend(loc="upper left", fontsize=8)
    fig.savefig(os.path.join(out, "fig5a_case2_configuration.png"), dpi=110)
    plt.close(fig)


def write_study(out, acc, curves) -> None:
    """All figures and CSVs of the study."""
    fig3(out, acc)
    for case, stem, what in ((1, "fig4_case1", "Case 1 (no errors)"), (2, "fig6_case2", "Case 2 (with errors)")):
        for b in range(3):
            items = [(sw, v) for sw, v in curves.items() if sw.case == case and sw.branch == b]
            _sweep_figure(os.path.join(out, f"{stem}_branch{b + 1}.png"), os.path.join(out, f"{stem}_branch{b + 1}.csv"),
                          f"{what}: branch {b + 1} parameter variation", items)
    fig5a(out)
