"""Dataset-only mode infers x_r where the episodes end, checks it against the data, and stops on a
reference the data do not support."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from contractlearn.cli import app
from contractlearn.data import Dataset
from contractlearn.data.resolve import system_for_data
from contractlearn.errors import InputError
from contractlearn.reference import check_reference, infer_reference
from independent_sims import torque_limited_pendulum, write_pendulum_csv

runner = CliRunner()
UPRIGHT = np.array([1.0, 0.0, 0.0])  # (cos, sin, omega) with theta = 0 upright


@pytest.fixture(scope="module")
def mixed(tmp_path_factory):
    """About half of the episodes end upright; the rest swing, torque-limited."""
    path = write_pendulum_csv(tmp_path_factory.mktemp("mixed") / "pendulum.csv", torque_limited_pendulum())
    return path, Dataset.load(path)


def test_the_densest_cluster_of_final_states_is_upright_and_passes_its_check(mixed):
    _, ds = mixed
    finals = np.stack([x[-1] for x, _ in ds.episodes()])
    upright = np.linalg.norm(finals - UPRIGHT, axis=1) < 0.1
    assert 0.4 < upright.mean() < 0.6  # the data set of the issue: about half end upright
    check = infer_reference(ds)
    assert np.linalg.norm(np.asarray(check.x_ref) - UPRIGHT) < 0.05
    assert check.passed and check.episodes_near >= 0.25 * check.episodes
    # the old estimate, the mean final state, is no state of the pendulum: cos^2 + sin^2 is far from 1
    mean = finals.mean(0)
    assert abs(mean[0] ** 2 + mean[1] ** 2 - 1) > 0.5
    old = check_reference(ds, mean, np.zeros(1))
    assert not old.passed and old.episodes_near == 0 and old.nearest_data_distance > old.radius


def test_check_counts_the_episodes_that_end_near_a_reference(tmp_path):
    """Known answers: three episodes end at 0, one at 10; the data box is [0, 10] (half-width 5)."""
    ends = [0.0, 0.0, 0.0, 10.0]
    rows = ["episode,t,x_a,u_b"] + [f"{e},{t * 0.1:.1f},{(1 - t) * 5.0 + t * end},0.0" for e, end in enumerate(ends)
                                    for t in (0, 1)]
    (tmp_path / "d.csv").write_text("\n".join(rows) + "\n")
    ds = Dataset.load(tmp_path / "d.csv")
    check = check_reference(ds, [0.1], [0.0])  # 0.1 / 5 = 0.02 in box-scaled units from the three ends
    assert (check.episodes_near, check.episodes) == (3, 4)
    assert check.nearest_data_distance == pytest.approx(0.02)
    assert check.passed
    far = check_reference(ds, [2.5], [0.0])  # 0.5 from the nearest state, no episode ends near it
    assert far.nearest_data_distance == pytest.approx(0.5) and far.episodes_near == 0 and not far.passed
    inferred = infer_reference(ds)
    assert inferred.x_ref == pytest.approx((0.0,)) and inferred.episodes_near == 3


def test_a_reference_the_data_do_not_support_stops_with_the_card_fields(tmp_path):
    """Every episode ends somewhere else: no cluster, so no reference. The error names the card's
    fields; --accept-reference runs on it, and the report is told the check failed."""
    rng = np.random.default_rng(0)
    rows = ["episode,t,x_a,x_b,u_c"]
    for e in range(12):
        x = rng.uniform(-1, 1, 2)
        for t in range(6):
            rows.append(f"{e},{t * 0.1:.1f},{x[0]},{x[1]},{rng.normal()}")
            x = x + 0.3 * rng.normal(size=2)
    (tmp_path / "walk.csv").write_text("\n".join(rows) + "\n")
    ds = Dataset.load(tmp_path / "walk.csv")
    with pytest.raises(InputError, match="x_ref") as info:
        system_for_data(ds, None, tmp_path / "walk.csv", None)
    for field in ("state_box", "control_box", "x_ref", "u_ref", "--accept-reference"):
        assert field in str(info.value)
    system, notes = system_for_data(ds, None, tmp_path / "walk.csv", None, accept_reference=True)
    assert "FAILED" in system.report_note and "FAILED" in notes[0]
    assert json.loads(json.dumps(system.describe()))["reference_note"] == system.report_note
    result = runner.invoke(app, ["reproduce", "--data", str(tmp_path / "walk.csv"), "--out", str(tmp_path / "o")])
    assert isinstance(result.exception, InputError) and "--accept-reference" in str(result.exception)
    assert not (tmp_path / "o" / "metrics.json").exists()
