"""scripts/fit_oracles.py: the run's own fit on the evaluator's views, beside
the fits with the true shape and with the true pose."""

import importlib.util
from pathlib import Path

import numpy as np

from s3d_model import metrics as E
from s3d_model.evaluate import open_subject, predictions

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "fit_oracles.py"
spec = importlib.util.spec_from_file_location("fit_oracles", SCRIPT)
fit_oracles = importlib.util.module_from_spec(spec)
spec.loader.exec_module(fit_oracles)


def test_the_runs_column_is_the_evaluators_fit_on_the_same_views(smoke_run, mug_dataset):
    res = fit_oracles.oracles(smoke_run, mug_dataset, split="test", views=1, log=lambda m: None)
    sub = open_subject(smoke_run, mug_dataset, "test", "val", 1, 0, None, "cpu",
                       lambda m: None)
    P, _ = predictions(sub)
    assert list(res["model_id"]) == list(P["model_id"]) and list(res["view"]) == list(P["view"])
    np.testing.assert_allclose(res["err_run"], E.rotation_error_deg(P["R"], P["R_gt"]),
                               atol=1e-3)
    n = len(P["model_id"])
    for key in ("err_true_shape", "misfit_run", "misfit_true_pose"):
        assert res[key].shape == (n,) and np.isfinite(res[key]).all()
    assert (res["misfit_run"] >= 0).all() and (res["err_true_shape"] <= 180.0).all()
    text = fit_oracles.table(res)
    assert text.splitlines()[2].startswith(f"| all | {n} |")


def test_a_run_without_a_fit_is_refused(smoke_run, mug_dataset, capsys):
    assert fit_oracles.main([str(smoke_run), str(mug_dataset), "--split", "test",
                             "--fit", "none"]) == 2
    assert "no test-time fit" in capsys.readouterr().err


def test_the_groups_are_those_of_the_off_catalogue_ids():
    assert fit_oracles._group("off-chair-tallback-003") == "tallback"
    assert fit_oracles._group("proc-mug-000001") == "-"
