"""Ground-truth writer: what really happened, beside the run, for tests and benches.

Files in ``out_dir``:

``truth.npz``
    one array per field (names carry frame and unit, see :data:`TICK_FIELDS`), rows at the
    truth rate (default: every physics tick): ``t_us`` (int64, simulated boot time), the
    vehicle state (``pos_ned_m``, ``vel_ned_m_s``, ``accel_ned_m_s2``, ``q_ned_from_body``,
    ``omega_frd_rad_s``, ``alpha_frd_rad_s2``, ``specific_force_frd_m_s2``), the actuators
    (``rotor_speed_rad_s``, ``motor_command`` = the delayed command the ESCs act on,
    ``fc_motor_command`` = the FC output computed at the start of the tick that led to this
    row, i.e. what SERVO_OUTPUT_RAW shows at ``t_us``),
    ``battery_voltage_v``, ``battery_current_a``, ``wind_ned_m_s``, and for convenience the
    FC-side signals (``imu_accel_frd_m_s2``, ``imu_gyro_frd_rad_s`` as streamed,
    ``att_q_ned_from_body`` / ``att_omega_frd_rad_s`` = the FC's attitude estimate,
    ``fc_armed``, ``fc_mode``). Motion-capture samples are event series of their own:
    ``mocap_t_us`` (delivery), ``mocap_t_measured_us``, ``mocap_pos_ned_m``,
    ``mocap_q_ned_from_body``.
``truth.yaml``
    seed, preset, the true lumped parameters, the full ``sim`` configuration, field units,
    row counts. Written at start and rewritten on close.

Memory is bounded: rows are buffered in flat C arrays (``array('d')``, one C-level extend
per tick) for one chunk (``chunk_rows``; a few ms to flush 5000 rows) and then appended to
``truth.parts/<array>.bin``; :meth:`TruthWriter.close` streams the parts into
``truth.npz`` array by array (never the whole run in memory) and deletes them. After a crash
the parts stay on disk; :func:`load_truth` reads either form.
"""

from __future__ import annotations

import os
import shutil
import zipfile
from array import array
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.lib import format as npformat

from dynest.tools.sim.samples import AttitudeEstimate, ImuSample, MocapSample, VehicleTruth

__all__ = ["TruthWriter", "load_truth", "TICK_FIELDS", "MOCAP_FIELDS"]

# name, width, unit/description. All float64 except the int fields below.
TICK_FIELDS: tuple[tuple[str, int, str], ...] = (
    ("pos_ned_m", 3, "m, world NED"),
    ("vel_ned_m_s", 3, "m/s, world NED"),
    ("accel_ned_m_s2", 3, "m/s^2, world NED, d2p/dt2 = dv/dt (zero at hover)"),
    ("q_ned_from_body", 4, "w,x,y,z; rotates body FRD vectors into NED"),
    ("omega_frd_rad_s", 3, "rad/s, body FRD"),
    ("alpha_frd_rad_s2", 3, "rad/s^2, body FRD"),
    ("specific_force_frd_m_s2", 3, "m/s^2, body FRD, ideal accelerometer"),
    ("rotor_speed_rad_s", 4, "rad/s, motors 1..4"),
    ("motor_command", 4, "0..1, command the ESCs act on (after the actuator delay)"),
    ("fc_motor_command", 4, "0..1, FC output this tick (SERVO_OUTPUT_RAW = 1000 + 1000 u)"),
    ("battery_voltage_v", 1, "V"),
    ("battery_current_a", 1, "A"),
    ("wind_ned_m_s", 3, "m/s, world NED"),
    ("imu_accel_frd_m_s2", 3, "m/s^2, body FRD, as streamed in HIGHRES_IMU (row = delivery)"),
    ("imu_gyro_frd_rad_s", 3, "rad/s, body FRD, as streamed in HIGHRES_IMU"),
    ("att_q_ned_from_body", 4, "FC attitude estimate (ATTITUDE_QUATERNION)"),
    ("att_omega_frd_rad_s", 3, "FC body rates (ATTITUDE_QUATERNION)"),
)
TICK_INT_FIELDS: tuple[tuple[str, str, str], ...] = (
    ("t_us", "int64", "us, simulated boot time"),
    ("fc_armed", "int8", "1 armed, 0 disarmed"),
    ("fc_mode", "int16", "ArduCopter custom mode number"),
)
MOCAP_FIELDS: tuple[tuple[str, int, str], ...] = (
    ("mocap_pos_ned_m", 3, "m, world NED, measured"),
    ("mocap_q_ned_from_body", 4, "w,x,y,z, measured"),
)
MOCAP_INT_FIELDS: tuple[tuple[str, str, str], ...] = (
    ("mocap_t_us", "int64", "us, delivery time"),
    ("mocap_t_measured_us", "int64", "us, measurement time (delivery - latency)"),
)

_NAN3 = (float("nan"),) * 3
_NAN4 = (float("nan"),) * 4


def _layout(fields: tuple[tuple[str, int, str], ...]) -> list[tuple[str, int, int]]:
    out, col = [], 0
    for name, width, _ in fields:
        out.append((name, col, width))
        col += width
    return out


_TICK_LAYOUT = _layout(TICK_FIELDS)
_TICK_COLS = sum(w for _, w, _ in TICK_FIELDS)
_MOCAP_LAYOUT = _layout(MOCAP_FIELDS)
_MOCAP_COLS = sum(w for _, w, _ in MOCAP_FIELDS)


def _all_arrays() -> list[tuple[str, np.dtype, int]]:
    out = [(n, np.dtype(d), 1) for n, d, _ in TICK_INT_FIELDS]
    out += [(n, np.dtype(np.float64), w) for n, w, _ in TICK_FIELDS]
    out += [(n, np.dtype(d), 1) for n, d, _ in MOCAP_INT_FIELDS]
    out += [(n, np.dtype(np.float64), w) for n, w, _ in MOCAP_FIELDS]
    return out


class TruthWriter:
    """Chunked ground-truth recorder (see the module docstring for the file layout)."""

    def __init__(
        self,
        out_dir: str | Path,
        *,
        rate_hz: float | None = None,
        chunk_rows: int = 5_000,
        metadata: Mapping[str, Any] | None = None,
    ) -> None:
        if chunk_rows < 1:
            raise ValueError(f"chunk_rows must be >= 1, got {chunk_rows}")
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.parts_dir = self.out_dir / "truth.parts"
        if self.parts_dir.exists():
            shutil.rmtree(self.parts_dir)
        self.parts_dir.mkdir()
        self.npz_path = self.out_dir / "truth.npz"
        self.yaml_path = self.out_dir / "truth.yaml"
        self._interval_us = 0 if not rate_hz else max(1, int(round(1e6 / rate_hz)))
        self._next_us: int | None = None
        self._chunk_rows = int(chunk_rows)
        self._new_buffers()
        self.flushes = 0
        self.rows_written = 0
        self.mocap_rows_written = 0
        self.closed = False
        self._metadata = dict(metadata or {})
        self._write_yaml(final=False)

    def _new_buffers(self) -> None:
        # flat C arrays: appending a row is one C-level extend, a flush is zero-copy
        self._rows = array("d")
        self._ints = array("q")
        self._mrows = array("d")
        self._mints = array("q")
        self._n = 0
        self._mn = 0

    # -- recording ---------------------------------------------------------------------

    def record(
        self,
        truth: VehicleTruth,
        imu: ImuSample | None,
        attitude: AttitudeEstimate | None,
        fc_motor_command: tuple[float, float, float, float] | list[float],
        armed: bool,
        mode: int,
        mocap: MocapSample | None = None,
    ) -> None:
        """Record one physics tick (decimated to the truth rate; mocap samples always)."""
        if mocap is not None:
            self._mrows.extend(mocap.pos_ned_m + mocap.q_ned_from_body)
            self._mints.extend((mocap.t_us, mocap.t_measured_us))
            self._mn += 1
        t = truth.t_us
        if self._interval_us:
            n = self._next_us
            if n is not None and t < n:
                return
            iv = self._interval_us
            self._next_us = (t if n is None or t - n >= iv else n) + iv
        u = tuple(fc_motor_command)
        if imu is not None:
            ia, ig = imu.accel_frd_m_s2, imu.gyro_frd_rad_s
        else:
            ia = ig = _NAN3
        if attitude is not None:
            aq, aw = attitude.q_ned_from_body, attitude.omega_frd_rad_s
        else:
            aq, aw = _NAN4, _NAN3
        self._rows.extend(
            truth.pos_ned_m
            + truth.vel_ned_m_s
            + truth.accel_ned_m_s2
            + truth.q_ned_from_body
            + truth.omega_frd_rad_s
            + truth.alpha_frd_rad_s2
            + truth.specific_force_frd_m_s2
            + tuple(truth.rotor_speed_rad_s)
            + tuple(truth.motor_command)
            + u
            + (truth.battery_voltage_v, truth.battery_current_a)
            + truth.wind_ned_m_s
            + ia
            + ig
            + aq
            + aw
        )
        self._ints.extend((t, 1 if armed else 0, int(mode)))
        self._n += 1
        if self._n >= self._chunk_rows:
            self.flush()

    def flush(self) -> None:
        """Append the buffered rows to the per-array part files (no-op when empty)."""
        if not self._n and not self._mn:
            return
        arrays = _to_arrays(self._rows, self._ints, self._mrows, self._mints)
        for name, arr in arrays.items():
            if arr.size:
                with open(self.parts_dir / f"{name}.bin", "ab") as f:
                    f.write(arr.tobytes())
        self.flushes += 1
        self.rows_written += self._n
        self.mocap_rows_written += self._mn
        self._new_buffers()

    def update_metadata(self, **items: Any) -> None:
        self._metadata.update(items)

    def close(self) -> Path:
        """Flush, merge the parts into ``truth.npz``, rewrite ``truth.yaml``; idempotent."""
        if self.closed:
            return self.npz_path
        self.flush()
        _merge_parts(self.parts_dir, self.npz_path)
        shutil.rmtree(self.parts_dir, ignore_errors=True)
        self.closed = True
        self._write_yaml(final=True)
        return self.npz_path

    # -- metadata ----------------------------------------------------------------------

    def _write_yaml(self, *, final: bool) -> None:
        doc: dict[str, Any] = dict(self._metadata)
        doc["complete"] = bool(final)
        doc["rows"] = int(self.rows_written)
        doc["mocap_rows"] = int(self.mocap_rows_written)
        doc["fields"] = {n: u for n, _, u in TICK_INT_FIELDS + MOCAP_INT_FIELDS}
        doc["fields"].update({n: u for n, _, u in TICK_FIELDS + MOCAP_FIELDS})
        tmp = self.yaml_path.with_suffix(".yaml.tmp")
        tmp.write_text(yaml.safe_dump(_plain(doc), sort_keys=False), encoding="utf-8")
        os.replace(tmp, self.yaml_path)


def _plain(obj: Any) -> Any:
    """numpy scalars / tuples -> plain YAML-safe values."""
    if isinstance(obj, Mapping):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, float) and obj != obj:
        return float("nan")
    return obj


def _to_arrays(rows, ints, mrows, mints) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    f = np.frombuffer(rows, dtype=np.float64).reshape(-1, _TICK_COLS)
    i = np.frombuffer(ints, dtype=np.int64).reshape(-1, 3)
    for k, (name, dt, _) in enumerate(TICK_INT_FIELDS):
        out[name] = i[:, k].astype(dt)
    for name, col, width in _TICK_LAYOUT:
        out[name] = f[:, col] if width == 1 else f[:, col : col + width]
    mf = np.frombuffer(mrows, dtype=np.float64).reshape(-1, _MOCAP_COLS)
    mi = np.frombuffer(mints, dtype=np.int64).reshape(-1, 2)
    for k, (name, dt, _) in enumerate(MOCAP_INT_FIELDS):
        out[name] = mi[:, k].astype(dt)
    for name, col, width in _MOCAP_LAYOUT:
        out[name] = mf[:, col] if width == 1 else mf[:, col : col + width]
    return {k: np.ascontiguousarray(v) for k, v in out.items()}


def _read_part(parts_dir: Path, name: str, dtype: np.dtype, width: int) -> np.ndarray:
    path = parts_dir / f"{name}.bin"
    if not path.exists():
        a = np.zeros(0, dtype=dtype)
    else:
        a = np.fromfile(path, dtype=dtype)
    n = a.size // width
    a = a[: n * width]
    return a if width == 1 else a.reshape(n, width)


def _part_rows(parts_dir: Path, name: str, dtype: np.dtype, width: int) -> int:
    path = parts_dir / f"{name}.bin"
    return path.stat().st_size // (dtype.itemsize * width) if path.exists() else 0


def _merge_parts(parts_dir: Path, dest: Path) -> None:
    """Stream the per-array part files into one .npz (bounded memory, one file open at a
    time). Arrays of one series are cut to their common length (an interrupted flush)."""
    specs = _all_arrays()
    tick_n = min(_part_rows(parts_dir, n, d, w) for n, d, w in specs if not n.startswith("mocap"))
    mocap_n = min(_part_rows(parts_dir, n, d, w) for n, d, w in specs if n.startswith("mocap"))
    tmp = dest.with_suffix(".tmp.npz")
    with zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
        for name, dtype, width in specs:
            n = mocap_n if name.startswith("mocap") else tick_n
            shape = (n,) if width == 1 else (n, width)
            with zf.open(name + ".npy", "w", force_zip64=True) as fp:
                npformat.write_array_header_1_0(
                    fp,
                    {"descr": npformat.dtype_to_descr(dtype), "fortran_order": False,
                     "shape": shape},
                )
                remaining = n * width * dtype.itemsize
                path = parts_dir / f"{name}.bin"
                if remaining and path.exists():
                    with open(path, "rb") as src:
                        while remaining > 0:
                            buf = src.read(min(remaining, 1 << 20))
                            if not buf:
                                break
                            fp.write(buf)
                            remaining -= len(buf)
    os.replace(tmp, dest)


def load_truth(out_dir: str | Path) -> dict[str, np.ndarray]:
    """Load ``truth.npz`` from ``out_dir`` (or the part files an interrupted run left)."""
    d = Path(out_dir)
    npz = d / "truth.npz"
    parts = d / "truth.parts"
    if parts.is_dir() and any(parts.glob("*.bin")):
        out = {n: _read_part(parts, n, dt, w) for n, dt, w in _all_arrays()}
        tick_n = min(len(v) for k, v in out.items() if not k.startswith("mocap"))
        mocap_n = min(len(v) for k, v in out.items() if k.startswith("mocap"))
        return {k: v[: mocap_n if k.startswith("mocap") else tick_n] for k, v in out.items()}
    if npz.exists():
        with np.load(npz) as z:
            return {k: z[k] for k in z.files}
    raise FileNotFoundError(f"no ground truth in {d}")
