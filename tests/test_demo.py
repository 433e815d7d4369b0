"""`etpo demo` as a user runs it: the default recording, the secure mode, the paper's gain."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
from service_procs import etpo_command

from etpo.shared.telemetry_read import read_recording

pytestmark = pytest.mark.network


def _demo(tmp_path: Path, run_id: str, *extra: str) -> subprocess.CompletedProcess[str]:
    res = subprocess.run(
        etpo_command("demo", "--speed", "0", "--runs-dir", str(tmp_path), "--run-id", run_id, *extra),
        capture_output=True,
        text=True,
        timeout=150,
    )
    assert res.returncode == 0, res.stdout + res.stderr
    return res


def _sent(tmp_path: Path, run_id: str) -> int:
    return int(json.loads((tmp_path / run_id / "sensor.json").read_text())["samples_sent"])


def test_the_demo_records_one_file_that_shows_the_whole_run(tmp_path: Path) -> None:
    res = _demo(tmp_path, "rec")
    rrd = tmp_path / "rec.rrd"
    assert f"rerun {rrd}" in res.stdout  # the command to open it is printed
    data = read_recording(rrd)
    for path in ("/plant/x/x1", "/plant/x/x2", "/plant/y/y1", "/events/y/y1", "/observer/upper/x1",
                 "/observer/lower/x2", "/observer/mid/x1"):
        assert path in data, f"{path} missing from the recording: {sorted(data)}"
    sent = _sent(tmp_path, "rec")
    assert len(data["/events/y/y1"][0]) == sent  # one marker per sample sent
    t_up, _ = data["/observer/upper/x1"]
    assert t_up.min() <= 1e-9 and t_up.max() >= 10.0 - 1e-9  # covers the horizon
    # The bracket in the recorded data itself, at the times where truth and estimate coincide.
    for i in (1, 2):
        t_x, x = data[f"/plant/x/x{i}"]
        t_e, up = data[f"/observer/upper/x{i}"]
        _, lo = data[f"/observer/lower/x{i}"]
        j = np.clip(np.searchsorted(t_x, t_e), 0, len(t_x) - 1)
        same = np.abs(t_x[j] - t_e) < 1e-9
        assert same.sum() >= 50, "too few common instants to check the bracket"
        assert np.all(up[same] >= x[j[same]] - 1e-12) and np.all(lo[same] <= x[j[same]] + 1e-12)


def test_the_secure_demo_runs_end_to_end_with_the_same_counts(tmp_path: Path) -> None:
    plain = _demo(tmp_path, "plain", "--rerun", "off")
    secure = _demo(tmp_path, "secure", "--secure", "--rerun", "off")
    assert _sent(tmp_path, "plain") == _sent(tmp_path, "secure") > 0
    for res in (plain, secure):
        assert "(equal)" in res.stdout and "held at all" in res.stdout
    assert (tmp_path / "secure" / "pki").is_dir()


def test_the_papers_three_tank_gain_is_reported_as_not_guaranteed(tmp_path: Path) -> None:
    res = _demo(tmp_path, "paper", "--example", "three-tank", "--gain", "paper", "--rerun", "off")
    assert "not guaranteed" in res.stdout and "Metzler" in res.stdout, res.stdout
