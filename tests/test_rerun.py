"""``--record rerun`` (an ``.rrd`` per episode) and ``--viewer rerun`` (a live stream), read back with
rerun's own reader (``rerun.chunk.RrdReader``, rerun-sdk 0.41).

A short R2 adaptor episode recorded by ``run --record rerun`` holds every entity of
``rerun_log.ENTITIES`` with one row per env step on the ``sim_time`` line, and its wrench, K, D,
alpha and poses are the episode's trace sample for sample; its camera rows decode to both scenes.
``eval --record rerun --video-every 2`` logs the steps without a frame from the trace (every step is
in the file, the cameras every second step); ``eval --viewer-url`` streams both stages to a headless
``rerun --serve-grpc`` that saves what it receives.
"""

from __future__ import annotations

import io
import json
import os
import signal
import socket
import subprocess
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mujoco")
pytest.importorskip("rerun")

import rerun.chunk as rerun_chunk

from cli_run import run_cli
from compliantvla.evaluation.plots import load_trace
from compliantvla.evaluation.rerun_log import APPLICATION_ID, ENTITIES, SERIES, TIMELINE

ENV = {"OPENBLAS_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}


def read_rrd(path: Path, recording_id: str | None = None) -> dict[str, dict]:
    """Per entity (no leading '/'): its temporal rows sorted by sim time, as ``{"time_s": [...],
    component: [...]}``, and its static components under ``"static"``."""
    reader = rerun_chunk.RrdReader(path)
    store = None
    if recording_id is not None:
        store = next(s for s in reader.recordings() if s.recording_id == recording_id)
    rows: dict[str, dict] = defaultdict(lambda: defaultdict(list))
    for chunk in reader.stream(store=store):
        entity = chunk.entity_path.lstrip("/")
        table = chunk.to_record_batch().to_pydict()
        comps = {k: v for k, v in table.items() if ":" in k}
        if chunk.is_static:
            rows[entity]["static"].append(comps)
            continue
        times = [t.total_seconds() for t in table[TIMELINE]]
        rows[entity]["time_s"].extend(times)
        for k, v in comps.items():
            rows[entity][k].extend(v)
    out: dict[str, dict] = {}
    for entity, cols in rows.items():
        order = np.argsort(cols["time_s"], kind="stable") if cols.get("time_s") else []
        out[entity] = {k: (v if k == "static" else [v[i] for i in order]) for k, v in cols.items()}
    return out


def _name(rrd: dict[str, dict]) -> str:
    """The recording's name (its ``RecordingInfo:name`` property)."""
    found = [
        row["RecordingInfo:name"] for row in rrd["__properties"]["static"] if "RecordingInfo:name" in row
    ]
    return found[-1][0][0]


def _scalars(entity_rows: dict) -> np.ndarray:
    return np.array(entity_rows["Scalars:scalars"], dtype=np.float64)


def _phase_changes(trace: dict) -> list[tuple[float, str]]:
    """(time, text) at each step whose phase (HOLD marked) differs from the step before."""
    out = []
    prev = None
    for t, ph, hold in zip(trace["time_s"], trace["phase"], trace["hold"], strict=True):
        text = (str(ph) or "-") + (" HOLD" if hold else "")
        if text != prev:
            out.append((float(t), text))
        prev = text
    return out


def check_recording_matches_trace(rrd: dict[str, dict], trace: dict, camera_every: int = 1) -> None:
    """Every entity there, one row per env step (cameras every ``camera_every``), values = trace."""
    n = len(trace["time_s"])
    for entity in ENTITIES:
        assert entity in rrd, f"{entity} missing; have {sorted(rrd)}"
    for entity, (field, names) in SERIES.items():
        rows = rrd[entity]
        np.testing.assert_allclose(rows["time_s"], trace["time_s"], atol=1e-9, err_msg=entity)
        values = _scalars(rows)
        want = np.asarray(trace[field], dtype=np.float64).reshape(n, -1)
        if field == "wrench_n":
            want = want[:, 3:] if entity.endswith("torque_nm") else want[:, :3]
        np.testing.assert_array_equal(values, want, err_msg=entity)  # float64 both ways: exact
        assert rows["static"][0]["SeriesLines:names"] == [list(names)]
    ee = rrd["world/ee"]
    np.testing.assert_allclose(
        np.array(ee["Transform3D:translation"], dtype=np.float64).reshape(n, 3), trace["ee_pos_m"], atol=1e-6
    )
    target = np.array(rrd["world/target"]["Points3D:positions"], dtype=np.float64).reshape(n, 3)
    np.testing.assert_allclose(target, trace["target_pos_m"], atol=1e-6)
    phases = list(zip(rrd["phase"]["time_s"], (t[0] for t in rrd["phase"]["TextLog:text"]), strict=True))
    if camera_every == 1:
        assert [p for _, p in phases] == [p for _, p in _phase_changes(trace)]
        np.testing.assert_allclose([t for t, _ in phases], [t for t, _ in _phase_changes(trace)], atol=1e-9)
    else:  # the phases in order, one entry per segment (live entries may come a few steps late)
        assert [p for _, p in phases] == [p for _, p in _phase_changes(trace)]
    from PIL import Image

    for cam in ("wrist", "overview"):
        rows = rrd[f"cameras/{cam}"]
        np.testing.assert_allclose(rows["time_s"], trace["time_s"][::camera_every], atol=1e-9)
        for blob in (rows["EncodedImage:blob"][0], rows["EncodedImage:blob"][-1]):
            img = np.asarray(Image.open(io.BytesIO(bytes(blob[0]))))
            assert img.shape == (224, 224, 3) and img.std() > 10.0, cam  # a scene, not a blank


def test_run_record_rerun_matches_the_trace(tmp_path: Path) -> None:
    steps = 40  # R2 seed 0 adaptor: free motion into contact within 40 steps
    res = run_cli(
        "run", "--task", "R2", "--stage", "adaptor", "--seed", "0", "--max-steps", str(steps),
        "--frames-every", "0", "--record", "rerun", "--out", str(tmp_path), env=ENV, timeout=300,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    episode = json.loads((tmp_path / "episode.json").read_text())
    assert episode["meta"]["record"] == ["rerun"] and episode["episode"]["steps"] == steps
    path = tmp_path / "episode.rrd"
    (store,) = rerun_chunk.RrdReader(path).recordings()
    assert store.application_id == APPLICATION_ID
    rrd = read_rrd(path)
    trace = load_trace(tmp_path / "trace.npz")
    check_recording_matches_trace(rrd, trace)
    assert _name(rrd) == "R2 adaptor seed 0"
    assert np.ptp(_scalars(rrd["gains/stiffness_n_per_m"])) > 0  # the coach moved K
    assert len(rrd["phase"]["time_s"]) >= 2  # at least two phases (free motion, then contact)
    assert not list(tmp_path.glob(".*.tmp.rrd"))  # renamed into place


def test_eval_record_rerun_every_step_in_the_file(tmp_path: Path) -> None:
    res = run_cli(
        "eval", "--tasks", "R2", "--episodes", "1", "--max-steps", "12", "--workers", "1", "--no-plots",
        "--record", "rerun,video", "--video-every", "2", "--out", str(tmp_path), env=ENV, timeout=300,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    meta = json.loads((tmp_path / "results.json").read_text())["meta"]
    assert meta["record"] == ["rerun", "video"]
    for stage in ("baseline", "adaptor"):
        trace = load_trace(tmp_path / "traces" / f"R2_{stage}_0.npz")
        assert len(trace["time_s"]) == 12
        check_recording_matches_trace(
            read_rrd(tmp_path / "rerun" / f"R2_{stage}_0.rrd"), trace, camera_every=2
        )
        assert (tmp_path / "videos" / f"R2_{stage}_0.mp4").stat().st_size > 0  # both sinks got frames


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # the server's --save stream has none
def test_eval_viewer_streams_live_to_a_rerun_server(tmp_path: Path) -> None:
    port = _free_port()
    saved = tmp_path / "live.rrd"
    rerun_cli = pytest.importorskip("rerun_cli")  # rerun-sdk's own binary (`rerun` is a wrapper around it)
    rerun_exe = Path(rerun_cli.__file__).with_name("rerun")
    if not rerun_exe.exists():
        pytest.skip(f"no rerun binary at {rerun_exe}")
    server = subprocess.Popen(  # a headless gRPC server that saves what it receives
        [str(rerun_exe), "--serve-grpc", "--port", str(port), "--save", str(saved)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 30
        while True:  # the server listens
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                assert time.monotonic() < deadline and server.poll() is None, "rerun server did not start"
                time.sleep(0.2)
        out = tmp_path / "eval"
        res = run_cli(
            "eval", "--tasks", "R2", "--episodes", "1", "--max-steps", "8", "--workers", "2", "--no-plots",
            "--viewer-url", f"rerun+http://127.0.0.1:{port}/proxy", "--out", str(out), env=ENV, timeout=300,
        )  # fmt: skip
        assert res.returncode == 0, res.stderr
        assert not (out / "rerun").exists()  # a live view keeps no file
        size, stable_since = -1, time.monotonic()
        while time.monotonic() - stable_since < 2.0:  # until the saved stream stops growing
            now = saved.stat().st_size if saved.exists() else 0
            if now != size:
                size, stable_since = now, time.monotonic()
            time.sleep(0.2)
    finally:
        server.send_signal(signal.SIGINT)
        try:
            server.wait(timeout=20)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()
    stores = rerun_chunk.RrdReader(saved).recordings()
    assert len(stores) == 2  # one recording per episode
    names = {}
    for store in stores:
        rrd = read_rrd(saved, store.recording_id)
        names[_name(rrd)] = rrd
    assert sorted(names) == ["R2 adaptor seed 0", "R2 baseline seed 0"]
    for stage in ("baseline", "adaptor"):
        trace = load_trace(out / "traces" / f"R2_{stage}_0.npz")
        check_recording_matches_trace(names[f"R2 {stage} seed 0"], trace)


def test_record_rerun_without_rerun_is_one_line(tmp_path: Path) -> None:
    for flags in (["--record", "rerun"], ["--viewer", "rerun"]):
        argv = ["run", "--task", "R2", "--max-steps", "2", *flags, "--out", str(tmp_path)]
        res = run_cli(*argv, timeout=60, without=["rerun"])
        assert res.returncode == 1, res.stderr
        assert "Traceback" not in res.stderr and len(res.stderr.strip().splitlines()) == 1, res.stderr
        assert "[rerun]" in res.stderr and flags[0] in res.stderr
        assert not (tmp_path / "episode.rrd").exists()


def test_viewer_url_with_nothing_listening_is_one_line(tmp_path: Path) -> None:
    port = _free_port()  # closed again: nothing listens there
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    res = run_cli(
        "eval", "--tasks", "R2", "--episodes", "1", "--viewer-url", url, "--out", str(tmp_path), env=ENV,
        timeout=60,
    )  # fmt: skip
    assert res.returncode == 1
    assert "Traceback" not in res.stderr and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert url in res.stderr and "rerun --serve" in res.stderr
