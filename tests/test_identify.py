"""Model identification from flight logs (codegen/identify/): recovers known parameters
from a synthetic log, writes a problem-file fragment the loader accepts, and refuses bad logs
with an error naming the column, row or parameter."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from click.testing import CliRunner
from conftest import PROBLEMS

from codegen.errors import IdentificationError
from codegen.identify.fit import identify
from codegen.identify.samples import COLUMNS, write_csv
from codegen.spec.loader import load_problem, spec_from_dict
from codegen.spec.models import ModelSpec
from codegen.symbolic.dynamics import euler_np

TRUE = ModelSpec(tau_phi=0.3, tau_theta=0.4, K_phi=0.9, K_theta=1.1, damping=(0.15, 0.25, 0.3))
PAPER_STD = np.array([0.01] * 3 + [0.005] * 3 + [0.001] * 2)


def synthetic(
    model: ModelSpec = TRUE, seconds: float = 40.0, agents: int = 2, seed: int = 1, roll=True
):
    """t, measured x (K+1, Na, 8), u (K, Na, 3): random input steps every 0.5 s (a weak
    feedback keeps the flight near hover) through the prediction model, plus sensor noise of
    the paper's standard deviations / 10."""
    ts = 0.05
    rng = np.random.default_rng(seed)
    k_max = int(round(seconds / ts))
    x = np.zeros((agents, 8))
    x[:, 2] = 1.0
    xs, us = [x.copy()], []
    u = np.tile([model.g, 0.0, 0.0], (agents, 1))
    for k in range(k_max):
        if k % 10 == 0:
            u = np.column_stack(
                [
                    model.g + rng.uniform(-1.5, 1.5, agents) - x[:, 5] - 0.5 * (x[:, 2] - 1),
                    (rng.uniform(-0.3, 0.3, agents) + 0.05 * x[:, 4]) * roll,
                    rng.uniform(-0.3, 0.3, agents) - 0.05 * x[:, 3],
                ]
            )
        x = euler_np(x, u, model, ts)
        xs.append(x.copy())
        us.append(u.copy())
    xm = np.stack(xs) + rng.standard_normal((k_max + 1, agents, 8)) * PAPER_STD / 10
    return np.arange(k_max + 1) * ts, xm, np.stack(us)


@pytest.fixture(scope="module")
def csv_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("ident") / "flight.csv"
    return write_csv(path, *synthetic())


def _check_recovered(m: ModelSpec) -> None:
    for name in ("tau_phi", "tau_theta", "K_phi", "K_theta"):
        assert getattr(m, name) == pytest.approx(getattr(TRUE, name), rel=0.02), name
    for got, want in zip(m.damping, TRUE.damping, strict=True):
        assert got == pytest.approx(want, rel=0.05)


def test_recovers_the_parameters_from_a_csv(csv_log):
    m = identify(csv_log)
    _check_recovered(m.model)
    assert m.fit.transitions == 2 * 800
    assert all(v > 0.99 for v in m.fit.r2.values()), m.fit.r2
    assert m.fit.rmse["phi"] < 5e-4 and m.fit.rmse["vx"] < 5e-3


def test_per_agent_fits_each_agent(csv_log):
    m = identify(csv_log, per_agent=True)
    assert m.agents is not None and sorted(m.agents) == [0, 1]
    for f in m.agents.values():
        _check_recovered(f.model)
        assert f.transitions == 800


def test_recovers_the_parameters_from_a_log_json(tmp_path):
    t, x, u = synthetic(seed=5)
    true = np.zeros_like(x)  # the log's x is the truth; identification reads x_measured
    d = {"t": t.tolist(), "x": true.tolist(), "x_measured": x.tolist(), "u": u.tolist(),
         "problem": {"model": {"g": 9.82}}}  # fmt: skip
    (tmp_path / "log.json").write_text(json.dumps(d))
    _check_recovered(identify(tmp_path).model)


def test_fragment_is_a_model_block_the_loader_accepts(csv_log, tmp_path):
    m = identify(csv_log, per_agent=True)
    frag = yaml.safe_load(m.write(tmp_path / "model.yaml").read_text())
    assert list(frag) == ["model"]
    base = load_problem(PROBLEMS / "formation.yaml").to_dict()
    base["model"] = frag["model"]
    spec = spec_from_dict(base, "model.yaml")
    _check_recovered(spec.model)


def test_figure_is_written(csv_log, tmp_path):
    png = identify(csv_log).figure(tmp_path / "fit.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# --------------------------------------------------------------------------- bad input


def _rows(path: Path) -> list[str]:
    return path.read_text().splitlines()


def _write(tmp_path: Path, lines: list[str]) -> Path:
    p = tmp_path / "bad.csv"
    p.write_text("\n".join(lines) + "\n")
    return p


def test_missing_columns_are_named(csv_log, tmp_path):
    lines = _rows(csv_log)
    cols = lines[0].split(",")
    keep = [i for i, c in enumerate(cols) if c not in ("vz", "theta_ref")]
    p = _write(tmp_path, [",".join(r.split(",")[i] for i in keep) for r in lines])
    with pytest.raises(IdentificationError, match=r"missing column\(s\) vz, theta_ref"):
        identify(p)


def test_non_finite_value_names_line_and_column(csv_log, tmp_path):
    lines = _rows(csv_log)
    cells = lines[41].split(",")
    cells[COLUMNS.index("phi")] = "nan"
    lines[41] = ",".join(cells)
    with pytest.raises(IdentificationError, match=r"bad.csv:42: column phi: not a finite"):
        identify(_write(tmp_path, lines))
    cells[COLUMNS.index("phi")] = "fast"
    lines[41] = ",".join(cells)
    with pytest.raises(IdentificationError, match=r"bad.csv:42: column phi: not a number"):
        identify(_write(tmp_path, lines))


def test_unsorted_and_duplicate_samples_are_named(csv_log, tmp_path):
    lines = _rows(csv_log)
    swapped = lines[:11] + [lines[13], lines[12], lines[11]] + lines[14:]  # agent 1/0 rows
    with pytest.raises(IdentificationError, match=r"bad.csv:\d+: column t: unsorted sample"):
        identify(_write(tmp_path, swapped))
    dup = lines[:21] + [lines[20]] + lines[21:]  # one sample of one agent twice
    with pytest.raises(IdentificationError, match=r"bad.csv:22: column t: duplicate sample"):
        identify(_write(tmp_path, dup))


def test_too_few_samples(csv_log, tmp_path):
    lines = _rows(csv_log)[:21]  # 10 samples per agent
    with pytest.raises(IdentificationError, match=r"too few samples: 18 transitions, need"):
        identify(_write(tmp_path, lines))


def test_unexcited_roll_names_the_roll_parameters(tmp_path):
    p = write_csv(tmp_path / "noroll.csv", *synthetic(seconds=10, roll=False))
    with pytest.raises(IdentificationError, match=r"cannot identify K_phi and tau_phi"):
        identify(p)


def test_hovering_at_constant_altitude_names_az(tmp_path):
    t, x, u = synthetic(seconds=10)
    x[:, :, 5] = np.random.default_rng(0).standard_normal(x.shape[:2]) * 1e-4  # vz ~ 0
    with pytest.raises(IdentificationError, match=r"cannot identify damping Az"):
        identify(write_csv(tmp_path / "flat.csv", t, x, u))


def test_collinear_attitude_names_the_parameters(tmp_path):
    """phi always at K phi_ref (no transient): tau and K cannot be told apart."""
    t, x, u = synthetic(seconds=10)
    x[:-1, :, 6] = u[:, :, 1] * 0.9  # phi_k = K phi_ref_k exactly
    with pytest.raises(IdentificationError, match=r"cannot identify K_phi and tau_phi: .*condi"):
        identify(write_csv(tmp_path / "coll.csv", t, x, u))


# --------------------------------------------------------------------------- the CLI


def test_identify_command(csv_log, tmp_path):
    from cli import main

    out, png = tmp_path / "m.yaml", tmp_path / "fit.png"
    r = CliRunner().invoke(
        main, ["identify", str(csv_log), "--out", str(out), "--per-agent", "--figure", str(png)]
    )
    assert r.exit_code == 0, r.output
    assert "tau_phi" in r.output and out.is_file() and png.is_file()
    bad = _write(tmp_path, ["t,agent,px", "0,0,0"])
    r = CliRunner().invoke(main, ["identify", str(bad), "--out", str(out)])
    assert r.exit_code == 2 and "missing column(s) py" in r.output
