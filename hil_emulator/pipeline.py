"""Offline pipeline (the paper's physical-system protocol): MCAP -> zero-phase low-pass -> finite
differences -> a data set ``{q, qd, qdd, tau}`` for ``learners``.

1. ``/sensors`` positions are put on the uniform 2 ms tick grid (gaps from dropped samples are
   linearly interpolated; the number of filled samples is reported in the metadata).
2. Zero-phase Butterworth low-pass (``scipy.signal.filtfilt``, order ``order``, cutoff
   ``cutoff_hz``) on each joint.
3. ``qd``, ``qdd`` by second-order central differences (``numpy.gradient``) of the filtered q.
4. ``tau``: the generalised force on the plant -- ``/truth`` ``tau`` where recorded (emulator), else
   ``/command`` ``tau_des`` (a real-robot log) -- filtered the same way, so q, qd, qdd, tau share the
   same phase. ``edge`` samples are trimmed at both ends (filter transients).
"""

from __future__ import annotations

import numpy as np
import scipy.signal

from hil_emulator.errors import McapSchemaError
from hil_emulator.mcap_io import LENIENT_SCHEMAS, TICK_NS, TOPIC_SCHEMAS, read_mcap

DT = TICK_NS * 1e-9


def _grid(msgs, key: str, ticks: np.ndarray) -> tuple[np.ndarray, int]:
    t = np.array([m.log_time // TICK_NS for m in msgs], dtype=np.int64)
    x = np.array([m.payload[key] for m in msgs], dtype=np.float64)
    if x.ndim != 2:
        raise McapSchemaError(f"field {key!r} must be a fixed-length array", topic=msgs[0].topic)
    out = np.stack([np.interp(ticks, t, x[:, j]) for j in range(x.shape[1])], -1)
    return out, int(len(ticks) - np.isin(ticks, t).sum())


def mcap_to_dataset(
    path, cutoff_hz: float = 20.0, order: int = 2, edge: int = 50, any_schema: bool = False
) -> tuple[dict, dict]:
    """Arrays ``{q, qd, qdd, tau, t}`` (``[N, n]``, ``t`` ``[N]``) and metadata from a recording.

    ``any_schema``: accept other recorders' schema names (:data:`~hil_emulator.mcap_io.LENIENT_SCHEMAS`).
    """
    expect = LENIENT_SCHEMAS if any_schema else TOPIC_SCHEMAS
    log = read_mcap(path, topics=("/sensors", "/truth", "/command"), expect=expect)
    sensors = log.topic("/sensors")
    if len(sensors) < 3 * edge + 10:
        raise McapSchemaError(
            f"too few /sensors samples ({len(sensors)}) for a data set", topic="/sensors", path=str(path)
        )
    t0, t1 = sensors[0].log_time // TICK_NS, sensors[-1].log_time // TICK_NS
    ticks = np.arange(t0, t1 + 1)
    q, filled = _grid(sensors, "q", ticks)
    if log.topic("/truth"):
        tau, _ = _grid(log.topic("/truth"), "tau", ticks)
        tau_source = "/truth.tau"
    elif log.topic("/command"):
        tau, _ = _grid(log.topic("/command"), "tau_des", ticks)
        tau_source = "/command.tau_des"
    else:
        raise McapSchemaError("recording has neither /truth nor /command for tau", path=str(path))
    b, a = scipy.signal.butter(order, cutoff_hz, fs=1.0 / DT)
    qf = scipy.signal.filtfilt(b, a, q, axis=0)
    tauf = scipy.signal.filtfilt(b, a, tau, axis=0)
    qd = np.gradient(qf, DT, axis=0)
    qdd = np.gradient(qd, DT, axis=0)
    sl = slice(edge, len(ticks) - edge)
    arrays = {"q": qf[sl], "qd": qd[sl], "qdd": qdd[sl], "tau": tauf[sl], "t": (ticks[sl] - t0) * DT}
    run = log.metadata.get("run", {})
    try:
        seed = int(run.get("seed", 0))
    except ValueError:
        seed = 0
    meta = {
        "system": run.get("system", "unknown"),
        "seed": seed,
        "split": "train",
        "generator": "hil_emulator.pipeline.mcap_to_dataset",
        "source": str(path),
        "dt": DT,
        "cutoff_hz": cutoff_hz,
        "filter_order": order,
        "edge_trim": edge,
        "filled_gaps": filled,
        "tau_source": tau_source,
        "run": run,
        "units": {
            "q": "rad or m",
            "qd": "rad/s or m/s",
            "qdd": "rad/s^2 or m/s^2",
            "tau": "N*m or N",
            "t": "s",
        },
    }
    return arrays, meta


def save_mcap_dataset(mcap_path, out_path, **kw) -> dict:
    """:func:`mcap_to_dataset` then ``sim.datasets.save_dataset(out_path, arrays, meta)``; returns meta."""
    from sim.datasets import save_dataset

    arrays, meta = mcap_to_dataset(mcap_path, **kw)
    save_dataset(out_path, arrays, meta)
    return meta
