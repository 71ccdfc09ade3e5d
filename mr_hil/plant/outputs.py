"""What a plant run leaves: DIR/summary.json, the time series, the terminal summary and (offline,
when asked) the whole run handed to rerun; for every mode, from typed values."""

from __future__ import annotations

import json
import math
import secrets
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from mr_hil import __version__
from mr_hil.node.life import law_failed, verdict
from mr_hil.recording.options import RerunOptions, RunContext


def summary_dict(run, seed: int | None, timeseries: str, extra: dict | None = None) -> dict:
    road = run.roads[0]
    with ThreadPoolExecutor(1) as pool:  # the hash on another core while the metrics run (both release the GIL)
        sha = pool.submit(run.fingerprint)
        metrics = run.metrics()
        sha = sha.result()
    out = {
        "tool": "plant-emulator",
        "version": __version__,
        "mode": "offline",
        "road": {"name": road.name, "description": road.description, "seed": seed},
        "damper": run.damper,
        "speed_kmh": float(run.speed_kmh[0]),
        "duration_s": float(run.end_s),
        "dt_s": run.dt_s,
        "integrator": {"method": "rk3 (Kutta), fixed step, compiled kernel", "steps": run.samples - 1,
                       "substeps": run.substeps},
        "parameters": run.params[0].source,
        "tyre": run.params[0].tyre_model,
        "interrupted": run.interrupted,
        "states_sha256": sha,
        "metrics": metrics,
        "timeseries": timeseries,
    }
    out.update(extra or {})
    return out


def offline_verdict(law_failed_ticks: int, interrupted: bool) -> dict:
    """An offline run judged as a run on the bus is: degraded where its law failed (fail-safe then)."""
    return verdict([law_failed(law_failed_ticks)] if law_failed_ticks else [], interrupted=interrupted)


def write_outputs(run, out_dir: Path, summary: dict, rerun: RerunOptions | None = None,
                  context: RunContext = RunContext()) -> None:
    """The files of the run; an offline run also goes to rerun when `rerun` enables it (after the files)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    recording = record_offline(run, rerun, context, summary) if rerun is not None and rerun.enabled else None
    kind = summary.get("timeseries", "csv")
    if kind != "none":
        run.write_timeseries(out_dir / f"timeseries.{kind}", kind)
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    if recording is not None:
        from mr_hil.recording import rerun_log  # lazy: 5 ms of imports that a run without rerun does not need

        rerun_log.stop(recording, hurry=run.interrupted)  # the outputs first: a viewer that does not answer cannot cost them


def record_offline(run, rerun: RerunOptions, context: RunContext, summary: dict):
    """An offline run handed to rerun, whole; returns the recording (its id goes in the summary)."""
    from mr_hil.recording import rerun_log  # lazy: 5 ms of imports that a run without rerun does not need

    rec_id = rerun.recording_id or rerun_log.recording_id("offline", secrets.randbits(32))
    rec = rerun_log.start(rerun, rec_id, context)
    log = rerun_log.PlantLog(rec, run.params[0], run.roads[0], float(run.speed_kmh[0]) / 3.6,
                             wait_when_full=not run.interrupted)
    log.add(run.t, run.signals())
    summary["rerun_recording_id"] = rec.recording_id
    return rec


def print_summary(summary: dict, out_dir: Path) -> None:
    m = summary["metrics"]
    what = summary["damper"] + (f" at {summary['voltage_v']:.2f} V" if "voltage_v" in summary else "")
    if "law" in summary:
        what = summary["law"]["name"]
    print(f"{summary['road']['name']}, {what}, {summary['speed_kmh']:g} km/h, {summary['duration_s']:g} s"
          + (" (interrupted)" if summary["interrupted"] else ""))
    settle = m["settling_time_s"]
    print(f"  peak heave {m['peak_heave_m'] * 1000:.2f} mm, pitch {math.degrees(m['peak_pitch_rad']):.3f} deg, "
          f"roll {math.degrees(m['peak_roll_rad']):.3f} deg")
    print(f"  RMS heave accel {m['rms_heave_accel_m_s2']:.3f} m/s2, Wk RMS {m['wk_rms_heave_accel_m_s2']:.3f} m/s2, "
          f"VDV {m['wk_vdv_heave_m_s1_75']:.3f} m/s1.75, settling "
          + (f"{settle:.2f} s" if settle is not None else "n/a"))
    files = ([f"timeseries.{summary['timeseries']}"] if summary.get("timeseries", "csv") != "none" else []) + ["summary.json"]
    print("  wrote " + " and ".join(str(out_dir / f) for f in files))
