"""``workers`` (parallel candidate probes) from where users set it to the closed loop:
``flightmet diagnose --workers N`` to ``diagnose``, the ``diagnosis_workers`` setting
through a job's ``diagnose_or_record`` to ``diagnose_outputs`` and on to
``diagnose_flight``."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import pytest

import processing.diagnostics.run as run
from service import cli, jobs
from service.settings import Settings


def _record(calls: list, result=()):
    def fake(*args, **kwargs):
        calls.append(kwargs)
        return list(result)
    return fake


@pytest.mark.parametrize(("argv", "want"), [([], 1), (["--workers", "2"], 2)])
def test_cli_workers_reach_diagnose(monkeypatch, tmp_path, argv, want):
    calls: list = []
    monkeypatch.setattr(run, "diagnose", _record(calls))
    code = cli.main(["diagnose", str(tmp_path), "--aircraft", "a.toml", "--report",
                     str(tmp_path / "r"), *argv])
    assert code == 0 and [c["workers"] for c in calls] == [want]


def test_cli_refuses_fewer_than_one_worker(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["diagnose", "in", "--aircraft", "a", "--report", "r", "--workers", "0"])
    assert exc.value.code == 2 and "--workers: want at least 1" in capsys.readouterr().err


def test_setting_defaults_to_one_and_is_read_from_the_environment(monkeypatch, tmp_path):
    assert Settings(data_dir=tmp_path).diagnosis_workers == 1
    monkeypatch.setenv("FLIGHTMET_DIAGNOSIS_WORKERS", "3")
    assert Settings(data_dir=tmp_path).diagnosis_workers == 3
    monkeypatch.setenv("FLIGHTMET_DIAGNOSIS_WORKERS", "0")
    with pytest.raises(ValueError, match="diagnosis_workers"):
        Settings(data_dir=tmp_path)


def test_setting_reaches_diagnose_outputs(monkeypatch, tmp_path):
    calls: list = []
    monkeypatch.setattr(jobs, "diagnose_outputs", _record(calls))
    ctx = SimpleNamespace(settings=Settings(data_dir=tmp_path, diagnosis_workers=2,
                                            diagnosis_alpha=0.02))
    stages = SimpleNamespace(update=lambda *a, **k: None, failed={})
    assert jobs.diagnose_or_record(ctx, SimpleNamespace(job_id="j"), stages, None, [], None)
    assert calls == [{"alpha": 0.02, "soundings": None, "workers": 2}]


def test_diagnose_outputs_hands_workers_to_each_flight(monkeypatch, tmp_path):
    calls: list = []
    monkeypatch.setattr(run, "diagnose_flight", _record(calls, result=[{}]))
    ingested = SimpleNamespace(flights=[SimpleNamespace(flight_id="F1")])
    outputs = [SimpleNamespace(flight_id="F1", folder=Path(tmp_path))]
    run.diagnose_outputs(ingested, outputs, None, workers=2)
    assert [c["workers"] for c in calls] == [2]


def test_flightmet_diagnose_with_two_workers_gives_the_serial_diagnosis(tmp_path):
    """A short simulated flight with its GPS lag left out: ``flightmet diagnose --workers 2``
    writes the diagnosis the serial loop writes (iterations, tests, estimates, what stays
    unexplained, the final model)."""
    import json

    from processing.simulation.run import simulate

    fid = simulate("short", 8, tmp_path, {"gps_lag": 90.0}, ["gps_lag"])["flights"][0][
        "flight_id"]
    args = [str(tmp_path / "drive"), "--aircraft", str(tmp_path / "aircraft.toml")]
    docs = {}
    for w in (1, 2):
        assert cli.main(["diagnose", *args, "--report", str(tmp_path / f"w{w}"),
                         "--workers", str(w)]) == 0
        docs[w] = json.loads((tmp_path / f"w{w}" / fid / "diagnosis.json").read_text())
    keys = ("iterations", "tested", "final_estimates", "unexplained", "final_model")
    assert [it["effect"] for it in docs[2]["iterations"]][:1] == ["gps_lag"]
    assert {k: docs[2].get(k) for k in keys} == {k: docs[1].get(k) for k in keys}
