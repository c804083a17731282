"""The rpsjax command: CSV in and out, clear one-line errors, no partial output."""

import json
import os

import numpy as np
import pytest

import rpsjax
from rpsjax.cli import OUTPUT_COLUMNS, main


def _read(path):
    with open(path) as f:
        header = f.readline().strip().split(",")
        rows = np.array([[float(x) for x in line.split(",")] for line in f if line.strip()])
    return header, rows


def test_ids_then_fds_round_trip(tmp_path):
    inp = tmp_path / "task.csv"
    inp.write_text("z,psi,theta\n1.9,5,-3\n1.7,-10,8\n")
    g = tmp_path / "g.json"
    g.write_text(json.dumps({"zeta": [0.01, -0.02, 0.0], "dq": 0.001}))
    assert main(["ids", "--input", str(inp), "--output", str(tmp_path / "ids.csv"), "--geometry", str(g), "--degrees"]) == 0
    header, rows = _read(tmp_path / "ids.csv")
    assert tuple(header) == OUTPUT_COLUMNS and rows.shape == (2, len(OUTPUT_COLUMNS))
    np.testing.assert_allclose(rows[:, 2:5], [[1.9, 5, -3], [1.7, -10, 8]], atol=1e-12)
    qcsv = tmp_path / "q.csv"
    qcsv.write_text("q1,q2,q3\n" + "\n".join(",".join(repr(float(v)) for v in r[6:9]) for r in rows) + "\n")
    assert main(["fds", "--input", str(qcsv), "--output", str(tmp_path / "fds.csv"), "--geometry", str(g), "--degrees"]) == 0
    _, back = _read(tmp_path / "fds.csv")
    np.testing.assert_allclose(back[:, :6], rows[:, :6], atol=1e-9)
    assert np.all(back[:, header.index("status")] == 0)


def test_unconverged_rows_are_written_in_order(tmp_path):
    inp = tmp_path / "q.csv"
    inp.write_text("q1,q2,q3\n1.9,1.9,1.9\n0.1,0.1,5.0\n1.95,1.9,2.0\n")
    out = tmp_path / "out.csv"
    assert main(["fds", "--input", str(inp), "--output", str(out)]) == 0
    header, rows = _read(out)
    status = rows[:, header.index("status")]
    assert len(rows) == 3 and status[0] == 0 and status[1] != 0 and status[2] == 0


@pytest.mark.parametrize(
    "text, needle",
    [
        ("", "line 1: empty file"),
        ("q1,q2\n1,2\n", "missing column(s) q3"),
        ("q1,q2,q3\n1.9,1.9,1.9\n1.9,abc,1.9\n", "line 3, column 2 (q2): not a number"),
        ("q1,q2,q3\n1.9,1.9\n", "line 2, column 3 (q3): missing value"),
    ],
)
def test_malformed_csv(tmp_path, capsys, text, needle):
    inp = tmp_path / "bad.csv"
    inp.write_text(text)
    out = tmp_path / "out.csv"
    assert main(["fds", "--input", str(inp), "--output", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and str(inp) in err and len(err.splitlines()) == 1
    assert not out.exists() and not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]


@pytest.mark.parametrize(
    "text, needle",
    [
        ('{"zeta": [0, 0, 0], "banana": 1}', "unknown geometry key(s) ['banana']"),
        ('{"zeta": [0, 0]}', "'zeta' must have shape (..., 3)"),
        ('{"zeta": [0, 0, 0],\n "kappa": }', "line 2 column"),
    ],
)
def test_malformed_geometry(tmp_path, capsys, text, needle):
    g = tmp_path / "g.json"
    g.write_text(text)
    inp = tmp_path / "q.csv"
    inp.write_text("q1,q2,q3\n1.9,1.9,1.9\n")
    assert main(["fds", "--input", str(inp), "--geometry", str(g), "--output", str(tmp_path / "o.csv")]) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and str(g) in err and len(err.splitlines()) == 1
    assert not (tmp_path / "o.csv").exists()


def test_missing_file(tmp_path, capsys):
    assert main(["ids", "--input", str(tmp_path / "nope.csv")]) == 2
    assert "nope.csv: cannot read" in capsys.readouterr().err


def test_geometry_json_round_trip(tmp_path):
    g = rpsjax.paper_case2()
    g.to_json(tmp_path / "g.json")
    back = rpsjax.Geometry.from_json(tmp_path / "g.json")
    for f in rpsjax.FIELDS:
        np.testing.assert_array_equal(np.asarray(getattr(back, f)), np.asarray(getattr(g, f)))
    partial = tmp_path / "p.json"
    partial.write_text('{"r_b": 1.1}')
    p = rpsjax.Geometry.from_json(partial)
    np.testing.assert_array_equal(np.asarray(p.r_b), [1.1, 1.1, 1.1])
    np.testing.assert_array_equal(np.asarray(p.beta), np.asarray(rpsjax.Geometry.nominal().beta))


def test_unconverged_rows_and_suspicious_inputs_are_named(tmp_path, capsys):
    inp = tmp_path / "q.csv"
    inp.write_text("q1,q2,q3\n1.9,1.9,1.9\n0.1,0.1,5.0\n")
    assert main(["fds", "--input", str(inp), "--output", str(tmp_path / "out.csv")]) == 0
    err = capsys.readouterr().err
    from rpsjax import Status

    status = [
        int(line.split(",")[OUTPUT_COLUMNS.index("status")]) for line in (tmp_path / "out.csv").read_text().splitlines()[1:]
    ]
    assert status[0] == 0 and status[1] != 0
    assert f"1 of 2 problems did not converge: row(s) 2 ({Status(status[1]).name})" in err and "DEGENERATE" not in err
    # alpha taken for an error angle: two branches coincide; the message says which fields are absolute.
    geo = tmp_path / "g.json"
    geo.write_text('{"alpha": [0, 0.01, 0]}')
    assert main(["fds", "--input", str(inp), "--geometry", str(geo), "--output", str(tmp_path / "out.csv")]) == 0
    err = capsys.readouterr().err
    assert "row(s) 1 (DEGENERATE), 2 (DEGENERATE)" in err
    assert "two platform or base joints coincide" in err and "alpha, beta (rad) are absolute values" in err
    task = tmp_path / "t.csv"
    task.write_text("z,psi,theta\n1.9,5,-3\n-1.0,0,0\n")
    assert main(["ids", "--input", str(task), "--output", str(tmp_path / "ids.csv")]) == 2
    assert "t.csv row(s) 1: |psi| or |theta| above pi/2 rad: degrees? add --degrees" in capsys.readouterr().err
    assert main(["ids", "--input", str(task), "--degrees", "--output", str(tmp_path / "ids.csv")]) == 0
    err = capsys.readouterr().err
    assert "row(s) 2 have z <= 0 (m)" in err and "degrees" not in err
    legs = tmp_path / "legs.csv"
    legs.write_text("q1,q2,q3\n-1,-1,-1\n")
    assert main(["fds", "--input", str(legs), "--output", str(tmp_path / "fds.csv")]) == 0
    assert "row(s) 1 have a leg length <= 0 (m)" in capsys.readouterr().err


@pytest.mark.parametrize(
    "args",
    [
        ["montecarlo", "--spec", "SPEC", "--grid", "1.8:1.9:2,-10:10:3,-10:10:3", "--samples", "4", "--out", "OUT"],
        ["montecarlo", "--spec", "SPEC", "--task", "1.9,5,5", "--samples", "4", "--out", "OUT"],
        [
            "calibration-study",
            "--spec",
            "SPEC",
            "--q",
            "Q",
            "--noise",
            "1e-5,1e-5",
            "--samples",
            "4",
            "--out",
            "OUT",
            "--grid",
            "1.8:1.9:2,-10:10:3,-10:10:3",
        ],
        ["tolerance", "--spec", "SPEC", "--task", "1.9,5,5"],
        ["design-calibration", "--n", "8", "--bounds", "z=1.8:1.9,psi=-10:10,theta=-10:10", "--output", "OUT"],
    ],
)
def test_degree_sized_angles_without_degrees_are_refused_by_every_command(tmp_path, capsys, args):
    (tmp_path / "spec.json").write_text('{"zeta": {"bound": 1e-3}}')
    (tmp_path / "q.csv").write_text("q1,q2,q3\n1.9,1.9,1.9\n")
    names = {"SPEC": "spec.json", "Q": "q.csv", "OUT": "out"}
    assert main([str(tmp_path / names[a]) if a in names else a for a in args]) == 2
    assert "above pi/2 rad: degrees? add --degrees" in capsys.readouterr().err


def test_extra_columns_are_carried_through_in_order(tmp_path):
    inp = tmp_path / "q.csv"
    inp.write_text("id,q1,stamp,q2,q3,x\nA7,1.9,2026-12-15T10:00,1.9,1.9,note\nB2,1.95,later,1.9,2.0,\n")
    assert main(["fds", "--input", str(inp), "--output", str(tmp_path / "out.csv")]) == 0
    lines = (tmp_path / "out.csv").read_text().splitlines()
    assert lines[0].split(",") == ["id", "stamp", "input_x", *OUTPUT_COLUMNS]
    assert lines[1].split(",")[:3] == ["A7", "2026-12-15T10:00", "note"] and lines[2].split(",")[:3] == ["B2", "later", ""]
    pose = rpsjax.fds(np.array([1.9, 1.9, 1.9]), rpsjax.Geometry.nominal()).pose
    np.testing.assert_allclose([float(v) for v in lines[1].split(",")[3:9]], pose, atol=1e-12)


def _clean_env(**extra):
    import os

    env = {
        k: v
        for k, v in os.environ.items()
        if not k.startswith("JAX_COMPILATION_CACHE") and k != "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"
    }
    env.update(extra)
    return env


#: A later process: an FDS of the row of test_cli_keeps_compiled_solvers_and_import_does_not with
#: the compilation cache in argv[1]; prints the pose and the functions it traced.
LATER = """
import json, sys
import jax.monitoring
import numpy as np
traced = []
jax.monitoring.register_event_duration_secs_listener(
    lambda event, secs, fun_name=None, **kw: traced.append(fun_name) if event.endswith("jaxpr_trace_duration") else None)
import rpsjax
on_import = jax.config.jax_compilation_cache_dir
rpsjax.enable_compilation_cache(sys.argv[1])
s = rpsjax.fds(np.array([[1.9, 2.0, 2.1]]), rpsjax.Geometry.nominal())
print(json.dumps({"pose": np.asarray(s.pose)[0].tolist(), "traced": traced, "on_import": on_import}))
"""


@pytest.mark.slow
def test_cli_keeps_compiled_solvers_and_import_does_not(tmp_path):
    """The command stores compiled programs in RPSJAX_CACHE_DIR, and the traced solver; --no-cache
    and RPSJAX_NO_CACHE do not; importing rpsjax sets no cache folder."""
    import json
    import subprocess
    import sys

    src = tmp_path / "q.csv"
    src.write_text("q1,q2,q3\n1.9,2.0,2.1\n")
    (tmp_path / "file").write_text("")
    run = lambda cache, output, *flags, **env: subprocess.run(  # noqa: E731
        [sys.executable, "-m", "rpsjax.cli", *flags, "fds", "--input", str(src), "--output", str(output)],
        env=_clean_env(RPSJAX_CACHE_DIR=str(cache), **env),
        capture_output=True,
        text=True,
    )
    assert run(tmp_path / "on", tmp_path / "o.csv").returncode == 0
    assert len(list((tmp_path / "on").iterdir())) > 0
    # The solver is kept traced too: a later process with the same shapes runs it without tracing
    # it and gets the command's numbers bit for bit (the CSV holds every float's repr).
    assert len(list((tmp_path / "on" / "rpsjax-programs").glob("_solve_one-*"))) == 1
    later = json.loads(
        subprocess.run(
            [sys.executable, "-c", LATER, str(tmp_path / "on")], env=_clean_env(), capture_output=True, text=True, check=True
        ).stdout
    )
    assert "_solve_one" not in later["traced"] and "_solve_one_stored" in later["traced"]
    assert later["pose"] == [float(v) for v in (tmp_path / "o.csv").read_text().splitlines()[1].split(",")[:6]]
    assert later["on_import"] is None  # importing rpsjax turned no cache on
    # The cache folder is made when the cache is turned on, before the outputs are checked: a
    # command stopped there by an output it cannot write (exit status 2, nothing compiled)
    # shows whether it was.
    blocked = tmp_path / "file" / "o.csv"
    assert run(tmp_path / "on_blocked", blocked).returncode == 2 and (tmp_path / "on_blocked").exists()
    assert run(tmp_path / "off", blocked, "--no-cache").returncode == 2
    assert run(tmp_path / "off_env", blocked, RPSJAX_NO_CACHE="1").returncode == 2
    assert not (tmp_path / "off").exists() and not (tmp_path / "off_env").exists()


@pytest.mark.parametrize(
    "args",
    [
        ["montecarlo", "--spec", "SPEC", "--q", "1.9,1.9,1.9", "--samples", "8", "--out", "BLOCKED"],
        ["study", "--quick", "--out", "BLOCKED"],
        ["calibration-study", "--spec", "SPEC", "--q", "Q", "--noise", "1e-5,1e-5", "--samples", "4", "--out", "BLOCKED"],
        ["calibrate", "--measurements", "M", "--output", "OK", "--report", "BLOCKED"],
        ["fds", "--input", "Q", "--output", "BLOCKED/x.csv"],
    ],
)
def test_outputs_are_checked_before_any_work(tmp_path, capsys, args):
    """An output that cannot be written (here under a file: refused to root as well) is a
    one-line error before anything is computed or written."""
    (tmp_path / "file").write_text("")
    (tmp_path / "spec.json").write_text('{"zeta": {"bound": 1e-3}}')
    (tmp_path / "q.csv").write_text("q1,q2,q3\n1.9,1.9,1.9\n")
    (tmp_path / "m.csv").write_text("q1,q2,q3,x,y,z,psi,theta,phi\n1.9,1.9,1.9,0,0,1.8,0,0,0\n")
    names = {"SPEC": "spec.json", "Q": "q.csv", "M": "m.csv", "OK": "identified.json", "BLOCKED": "file/out"}
    argv = [str(tmp_path / names[a]) if a in names else a.replace("BLOCKED", str(tmp_path / "file/out")) for a in args]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "file/out" in err and ("Not a directory" in err or "does not exist" in err)
    assert sorted(os.listdir(tmp_path)) == ["file", "m.csv", "q.csv", "spec.json"]


def test_ctrl_c_in_a_long_run_says_how_to_resume(tmp_path, capsys, monkeypatch):
    from rpsjax import _monte_carlo as monte_carlo

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(monte_carlo, "montecarlo", interrupted)
    (tmp_path / "spec.json").write_text('{"zeta": {"bound": 1e-3}}')
    out = tmp_path / "run"
    argv = ["montecarlo", "--spec", str(tmp_path / "spec.json"), "--q", "1.9,1.9,1.9", "--samples", "8", "--out", str(out)]
    assert main(argv) == 130
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"checkpointed in {out}/" in err and "--resume" in err


@pytest.mark.parametrize(
    "args, needle",
    [
        (
            ["tolerance", "--spec", "SPEC", "--q", "0.3,0.3,0.3"],
            "--q 0.3,0.3,0.3: the legs cannot be assembled by this geometry (status STATIONARY)",
        ),
        (["tolerance", "--spec", "SPEC", "--q", "nan,1.9,1.9"], "(status NONFINITE)"),
        (["tolerance", "--spec", "SPEC", "--q", "1.9,1.9,1.9", "--shrink", "0,-1"], "--shrink factors must be finite and > 0"),
        (["tolerance", "--spec", "EMPTY", "--q", "1.9,1.9,1.9"], "the tolerance spec names no parameter"),
        (["identifiability", "--q", "HEADER"], "header.csv: no data rows after the header"),
        (["fds", "--input", "HEADER"], "header.csv: no data rows after the header"),
        (["fds", "--input", "Q", "--geometry", "NEGATIVE"], "geometry 'r_b' is a radius and must be > 0 m"),
        (["fds", "--input", "Q", "--geometry", "DEGREES"], "geometry 'alpha' has values beyond 2 pi rad"),
        (
            ["montecarlo", "--spec", "SPEC", "--q", "NAN", "--samples", "4", "--out", "OUT"],
            "nan.csv: row(s) 2 contain NaN or inf",
        ),
    ],
)
def test_bad_input_is_one_line_naming_it(tmp_path, capsys, args, needle):
    files = {
        "SPEC": ("spec.json", '{"zeta": {"bound": 1e-3}}'),
        "EMPTY": ("empty.json", "{}"),
        "HEADER": ("header.csv", "q1,q2,q3\n"),
        "Q": ("q.csv", "q1,q2,q3\n1.9,1.9,1.9\n"),
        "NEGATIVE": ("neg.json", '{"r_b": -1}'),
        "DEGREES": ("deg.json", '{"alpha": [0, 120, 240]}'),
        "NAN": ("nan.csv", "q1,q2,q3\n1.9,1.9,1.9\nnan,1.9,1.9\n"),
        "OUT": ("out", None),
    }
    argv = []
    for a in args:
        if a in files:
            name, text = files[a]
            if text is not None:
                (tmp_path / name).write_text(text)
            a = str(tmp_path / name)
        argv.append(a)
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err, err


def test_fds_all_names_non_finite_rows_apart_from_unassemblable_ones(tmp_path, capsys):
    inp = tmp_path / "q.csv"
    inp.write_text("q1,q2,q3\n1.9,1.9,1.9\nnan,1.9,1.9\n0.1,0.1,5.0\n")
    assert main(["fds", "--all", "--input", str(inp), "--output", str(tmp_path / "out.csv")]) == 0
    err = capsys.readouterr().err
    assert "row(s) 2 contain NaN or inf legs" in err and "row(s) 3 cannot be assembled" in err


def test_result_files_are_standard_json():
    from rpsjax._files import json_text

    text = json_text({"a": float("inf"), "b": [1.0, float("nan")], "c": {"d": -float("inf")}})
    assert json.loads(text, parse_constant=lambda c: pytest.fail(f"non-standard {c}")) == {
        "a": None,
        "b": [1.0, None],
        "c": {"d": None},
    }
