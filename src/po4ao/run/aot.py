"""A loop's telemetry (:class:`~po4ao.run.telemetry.LoopTelemetry`) as a file of the Adaptive Optics Telemetry
standard (AOT, FITS), written and read with ``aotpy``: :func:`write_aot` and :func:`read_aot` round-trip all of it.
aotpy is the optional extra ``po4ao[aot]`` and is imported only here, inside the two functions.

AOT mapping (one ``AOSystem``, ``ao_mode='SCAO'``; ``loop`` its ``ControlLoop``, ``dm`` its ``DeformableMirror``):

* signals ``s_t`` (T, n_signals): the sensor's ``measurements`` (T, 1, n_signals), a ``Pyramid`` of dimension 1 (the
  standard has no generic sensor: our ideal sensor and unknown ones are written so too, their kind in PO4SENS);
* commands ``v_t`` (T, n_act): ``loop.commands`` (unit: the model's, e.g. ``nm``); the observations ``o_t = R s_t``:
  ``loop.residual_commands`` (derived, not read back);
* reconstructor: ``loop.control_matrix`` (n_act, 1, n_signals); modal basis: ``loop.modes_to_commands``, with
  ``n_controlled`` in its header (NCTRL); frame rate and delay (frames): ``loop.framerate``, ``loop.delay``;
* integrator gain and leak: ``loop.time_filter_num`` [[g]] and ``time_filter_den`` [[1, -leak]] (and PO4GAIN, PO4LEAK);
* valid actuators in the RTC's order: ``dm.actuator_coordinates`` (grid cell times the pitch, m; in cells when PO4PITCH
  is 0) and ``dm.n_valid_actuators``; stroke: ``dm.stroke`` (m, for a length unit) and PO4STRK (the unit);
* atmosphere: ``AtmosphericParameters`` ``r0`` at ``wavelength``, ``layers_height``, ``layers_relative_weight`` (Cn2),
  ``layers_l0``, ``layers_wind_speed``, ``layers_wind_direction`` (the bench's convention, stated in its header);
* telescope: ``MainTelescope.enclosing_diameter``, ``obstruction_diameter``; the bench's configuration:
  ``AOSystem.config`` (JSON); the controller, the sensor kind, the seed, the unit: primary header PO4CTRL, PO4SENS,
  PO4SEED, PO4UNIT (PO4AOTEL: the layout's version).

What the standard has no field for goes into one extra binary table ``PO4AO`` (one row), where aotpy keeps what it
does not know (``AOTFITSReader.get_extra_data``): ``ACTMAP`` (ny, nx) the actuator grid (-1 off it, else the index in
the command vector, as AOT's ``subaperture_mask``), ``INNER`` the inner product, ``PISTON``, ``RECAPREC`` the recapture
reconstructor, ``INITCMD`` the command on the mirror before frame 0, ``TRUERMS`` a simulator's true residual per
frame (nm; reports only). A file without it (a foreign AOT file) is read from the standard fields alone: the grid
from the actuator coordinates, the identity as modal basis if it has none.
"""


from __future__ import annotations

import json
import math
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from po4ao.infra.filecheck import check_fits
from po4ao.infra.io import atomic_write
from po4ao.loop import ActuatorGrid, GridError, LoopModel, LoopModelError
from po4ao.run.telemetry import Atmosphere, LoopTelemetry, TelemetryError

EXTRA = "pip install 'po4ao[aot]'"
FORMAT = 1
"""Version of the po4ao layout inside the AOT file (primary header ``PO4AOTEL``)."""
_LENGTH_UNITS = {"m": 1.0, "mm": 1e-3, "um": 1e-6, "nm": 1e-9}
MAX_AOT_BYTES = 16 << 30
"""The most an AOT file's data may hold once read (a minute at 1 kHz of a 40x40 pyramid's signals is ~1 GiB)."""


def _aotpy() -> Any:
    try:
        import aotpy
    except ImportError:
        raise TelemetryError(f"AOT telemetry needs the aotpy package ({EXTRA})") from None
    return aotpy


# -- writing -------------------------------------------------------------------------------------------------
def write_aot(telemetry: LoopTelemetry, path: str | Path) -> Path:
    """Write ``telemetry`` as an AOT FITS file at ``path``, atomically (a temporary beside it, then a rename)."""
    aotpy = _aotpy()
    from aotpy.io.fits import AOTFITSWriter
    from astropy.io import fits

    tel, m, path = telemetry, telemetry.model, Path(path)
    unit = m.unit
    frames = aotpy.Time(uid="LOOP FRAMES", frame_numbers=[float(i) for i in range(tel.frames)])
    cfg = tel.config or {}
    scope = cfg.get("telescope", {})
    diameter = scope.get("diameter_m")
    telescope = aotpy.MainTelescope(uid="TELESCOPE", enclosing_diameter=diameter,
                                    obstruction_diameter=None if diameter is None
                                    else diameter * scope.get("obstruction_ratio", 0.0))
    star = aotpy.NaturalGuideStar(uid="GUIDE STAR")
    wfs = aotpy.Pyramid(uid="WFS", source=star, n_sides=4, dimensions=1, n_valid_subapertures=m.n_signals,
                        wavelength=cfg.get("wfs", {}).get("wavelength_m"),
                        measurements=aotpy.Image("WFS MEASUREMENTS", tel.signals[:, None, :], time=frames))
    pitch = tel.actuator_pitch_m or 1.0
    rows, cols = np.divmod(m.grid.index, m.grid.shape[1])
    scale = _LENGTH_UNITS.get(unit)
    dm = aotpy.DeformableMirror(
        uid="DM", telescope=telescope, n_valid_actuators=m.n_actuators,
        actuator_coordinates=[aotpy.Coordinates(float(c * pitch), float(r * pitch)) for r, c in zip(rows, cols)],
        stroke=m.stroke * scale if scale is not None and math.isfinite(m.stroke) else None)
    m2c = aotpy.Image("MODES TO COMMANDS", m.modal_basis, unit=unit,
                      metadata=[aotpy.Metadatum("NCTRL", m.n_controlled, "leading modes controlled")])
    loop = aotpy.ControlLoop(
        uid="HO LOOP", commanded_corrector=dm, input_sensor=wfs, time=frames, framerate=m.frame_rate_hz,
        delay=float(m.delay_frames), commands=aotpy.Image("DM COMMANDS", tel.commands, unit=unit, time=frames),
        residual_commands=aotpy.Image("RESIDUAL COMMANDS", tel.observations(), unit=unit, time=frames),
        control_matrix=aotpy.Image("CONTROL MATRIX", m.reconstructor[:, None, :]), modes_to_commands=m2c,
        time_filter_num=None if tel.gain is None else aotpy.Image("TIME FILTER NUM", np.array([[tel.gain]])),
        time_filter_den=None if tel.gain is None else aotpy.Image("TIME FILTER DEN", np.array([[1.0, -m.leak]])))
    atmosphere = [] if tel.atmosphere is None else [_atmosphere(aotpy, tel.atmosphere)]
    meta = {"PO4AOTEL": (FORMAT, "po4ao telemetry layout"), "PO4CTRL": (tel.controller, "controller"),
            "PO4SENS": (tel.sensor, "sensor kind"), "PO4UNIT": (unit, "command unit"),
            "PO4LEAK": (m.leak, "integrator leak"),
            "PO4STRK": (m.stroke if math.isfinite(m.stroke) else 0.0, "stroke, command unit (0: none)"),
            "PO4PITCH": (tel.actuator_pitch_m or 0.0, "actuator pitch m (0: coords in cells)")}
    if tel.gain is not None:
        meta["PO4GAIN"] = (tel.gain, "integrator gain")
    if tel.seed is not None:
        meta["PO4SEED"] = (int(tel.seed), "turbulence seed")
    system = aotpy.AOSystem(ao_mode="SCAO", name=tel.name, main_telescope=telescope, sources=[star],
                            wavefront_sensors=[wfs], wavefront_correctors=[dm], loops=[loop],
                            atmosphere_params=atmosphere, config=json.dumps(tel.config) if tel.config else None,
                            metadata=[aotpy.Metadatum(k, v, c) for k, (v, c) in meta.items()])
    hdus = AOTFITSWriter(system).get_hdulist()
    hdus.append(_extra_table(fits, tel))
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda tmp: hdus.writeto(tmp, overwrite=True))
    return path


def _atmosphere(aotpy: Any, atm: Atmosphere) -> Any:
    def layers(name: str, values: Any, unit: str | None = None, note: str | None = None) -> Any:
        md = [aotpy.Metadatum("CONVENT", note)] if note else []
        return aotpy.Image(name, np.asarray(values, dtype=np.float64)[None, :], unit=unit, metadata=md)

    n = len(atm.heights_m)
    return aotpy.AtmosphericParameters(
        uid="ATMOSPHERE", wavelength=atm.r0_wavelength_m, r0=[atm.r0_m],
        layers_relative_weight=layers("ATM LAYERS WEIGHT", atm.cn2_fractions),
        layers_height=layers("ATM LAYERS HEIGHT", atm.heights_m, "m"),
        layers_l0=layers("ATM LAYERS L0", [atm.L0_m] * n, "m"),
        layers_wind_speed=layers("ATM LAYERS WIND SPEED", atm.wind_speeds_mps, "m/s"),
        layers_wind_direction=layers("ATM LAYERS WIND DIRECTION", atm.wind_directions_deg, "deg",
                                     "from, deg from +x towards +y in the pupil"))


def _extra_table(fits: Any, tel: LoopTelemetry) -> Any:
    m = tel.model
    actmap = np.full(m.grid.shape, -1, dtype=np.int32)
    actmap.reshape(-1)[m.grid.index] = np.arange(m.n_actuators, dtype=np.int32)
    arrays = {"ACTMAP": actmap, "INNER": m.inner_product, "PISTON": m.piston, "RECAPREC": m.recapture_reconstructor,
              "INITCMD": tel.initial_command, "TRUERMS": tel.truth_residual_rms_nm}
    cols = []
    for name, a in arrays.items():
        if a is None:
            continue
        a = np.asarray(a)
        code = "J" if a.dtype.kind in "iu" else ("E" if a.dtype == np.float32 else "D")
        cols.append(fits.Column(name=name, format=f"{a.size}{code}", dim=str(tuple(reversed(a.shape))) if a.ndim > 1
                                else None, array=a[None]))
    return fits.BinTableHDU.from_columns(cols, name="PO4AO")


# -- reading -------------------------------------------------------------------------------------------------
def read_aot(path: str | Path) -> LoopTelemetry:
    """Read an AOT file (po4ao's, or another system's with a control loop of a deformable mirror); every problem is
    one :class:`TelemetryError` naming the file and the field."""
    path = Path(path)
    aotpy = _aotpy()
    from aotpy.io.fits import AOTFITSReader
    from aotpy.io.fits._file import AOTVerificationException

    if not path.is_file():
        raise TelemetryError(f"{path}: no such file")
    # declared sizes and every card, before aotpy reads any data
    check_fits(path, TelemetryError, max_bytes=MAX_AOT_BYTES, what="AOT file")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # aotpy's verification notes (our extra table among them)
            system = AOTFITSReader(path, memmap=False).get_system()
        extra = _extras(path)
    except TelemetryError as exc:
        raise TelemetryError(f"{path}: {exc}") from None
    except (AOTVerificationException, OSError, ValueError, TypeError, KeyError, IndexError, EOFError) as exc:
        raise TelemetryError(f"{path}: not a readable AOT file ({str(exc).splitlines()[0][:160]})") from None
    try:
        return _telemetry(aotpy, system, extra)
    except (TelemetryError, LoopModelError, GridError) as exc:
        raise TelemetryError(f"{path}: {exc}") from None
    except (ValueError, TypeError, IndexError) as exc:  # a header value or an image of the wrong kind
        raise TelemetryError(f"{path}: a field of the wrong type ({str(exc).splitlines()[0][:120]})") from None


def _extras(path: Path) -> dict[str, np.ndarray]:
    """The extra table ``PO4AO`` (aotpy keeps it aside as data it does not know), read with astropy."""
    from astropy.io import fits

    with fits.open(path, memmap=False) as hdus:
        if "PO4AO" not in hdus:
            return {}
        hdu = hdus["PO4AO"]
        if not isinstance(hdu, fits.BinTableHDU) or len(hdu.data) != 1:
            raise TelemetryError("PO4AO: the extra table must be a binary table of one row")
        out = {}
        for c in hdu.columns:
            a = np.array(hdu.data[c.name][0])
            out[c.name] = a.astype(a.dtype.newbyteorder("="))
        return out


def _data(image: Any, name: str, ndim: tuple[int, ...]) -> np.ndarray:
    if image is None or getattr(image, "data", None) is None:
        raise TelemetryError(f"{name}: missing")
    a = np.asarray(image.data)
    if a.ndim not in ndim or a.dtype.kind not in "fiu":
        raise TelemetryError(f"{name}: expected a real array of {' or '.join(map(str, ndim))} dimensions, got "
                             f"{a.dtype} of shape {a.shape}")
    return a.astype(a.dtype.newbyteorder("="))


def _telemetry(aotpy: Any, system: Any, extra: dict[str, np.ndarray]) -> LoopTelemetry:
    loops = [lp for lp in system.loops if isinstance(lp, aotpy.ControlLoop)
             and isinstance(lp.commanded_corrector, aotpy.DeformableMirror)]
    if not loops:
        raise TelemetryError("loops: no control loop commanding a deformable mirror")
    loop = loops[0]
    dm, wfs = loop.commanded_corrector, loop.input_sensor
    meta = {md.key: md.value for md in system.metadata}
    signals = _data(wfs.measurements, f"WavefrontSensor '{wfs.uid}' measurements", (2, 3))
    signals = signals.reshape(signals.shape[0], -1)
    commands = _data(loop.commands, f"Loop '{loop.uid}' commands", (2,))
    rec = _data(loop.control_matrix, f"Loop '{loop.uid}' control_matrix", (2, 3))
    rec = rec.reshape(rec.shape[0], -1)
    n_act = commands.shape[1]
    if rec.shape != (n_act, signals.shape[1]):
        raise TelemetryError(f"Loop '{loop.uid}' control_matrix: expected ({n_act} actuators, {signals.shape[1]} "
                             f"signals) from the commands and the measurements, got {rec.shape}")
    if dm.n_valid_actuators != n_act:
        raise TelemetryError(f"DeformableMirror '{dm.uid}' n_valid_actuators: {dm.n_valid_actuators}, the commands "
                             f"hold {n_act}")
    pitch = _scalar(meta.get("PO4PITCH"), "PO4PITCH") or 0.0
    grid = _grid(dm, extra, n_act, pitch)
    if loop.modes_to_commands is not None:
        m2c = _data(loop.modes_to_commands, f"Loop '{loop.uid}' modes_to_commands", (2,))
        n_ctrl = _scalar(loop.modes_to_commands.metadata_to_dict().get("NCTRL", m2c.shape[1]), "NCTRL", whole=True)
    else:
        m2c, n_ctrl = np.eye(n_act), n_act  # a zonal loop: every actuator its own mode
    for field_, value in (("framerate", loop.framerate), ("delay", loop.delay)):
        if value is None:
            raise TelemetryError(f"Loop '{loop.uid}' {field_}: missing")
    if float(loop.delay) != round(float(loop.delay)):
        raise TelemetryError(f"Loop '{loop.uid}' delay: must be a whole number of frames, got {loop.delay:g}")
    unit = str(meta.get("PO4UNIT") or loop.commands.unit or "command")
    num, den = loop.time_filter_num, loop.time_filter_den
    leak = _scalar(meta.get("PO4LEAK"), "PO4LEAK")
    if leak is None:
        d = None if den is None else np.asarray(den.data, dtype=float).ravel()
        leak = -d[1] / d[0] if d is not None and d.size == 2 and d[0] else 1.0
    gain = _scalar(meta.get("PO4GAIN"), "PO4GAIN")
    if gain is None and num is not None and np.asarray(num.data).size == 1:
        gain = float(np.asarray(num.data).ravel()[0])
    stroke = _scalar(meta.get("PO4STRK"), "PO4STRK")
    if stroke is None and dm.stroke is not None and unit in _LENGTH_UNITS:
        stroke = dm.stroke / _LENGTH_UNITS[unit]
    model = LoopModel(grid=grid, reconstructor=rec, modal_basis=m2c, n_controlled=n_ctrl,
                      delay_frames=round(float(loop.delay)), leak=float(leak),
                      stroke=float(stroke) if stroke else math.inf, frame_rate_hz=float(loop.framerate), unit=unit,
                      inner_product=extra.get("INNER"), piston=extra.get("PISTON"),
                      recapture_reconstructor=extra.get("RECAPREC"))
    sensor = str(meta.get("PO4SENS") or ("shack-hartmann" if isinstance(wfs, aotpy.ShackHartmann) else "pyramid"))
    config = None
    if system.config:
        try:
            config = json.loads(system.config)
        except ValueError:
            config = None  # another system's free text
    return LoopTelemetry(signals=signals, commands=commands, model=model, initial_command=extra.get("INITCMD"),
                         atmosphere=_read_atmosphere(system.atmosphere_params), controller=str(meta.get("PO4CTRL",
                         "unknown")), gain=None if gain is None else float(gain), sensor=sensor,
                         truth_residual_rms_nm=extra.get("TRUERMS"),
                         seed=_scalar(meta.get("PO4SEED"), "PO4SEED", whole=True),
                         name=str(system.name or "unknown")[:64], config=config if isinstance(config, dict) else None,
                         actuator_pitch_m=pitch or None)


def _scalar(value: Any, key: str, whole: bool = False) -> Any:
    """A header value read as a finite real number (a whole one for ``whole``), or None where absent."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
            or not math.isfinite(float(value)) or (whole and (float(value) != int(value) or abs(int(value)) >= 2**63)):
        raise TelemetryError(f"{key}: must be a finite {'whole ' if whole else ''}number, got {str(value)[:40]!r}")
    return int(value) if whole else float(value)


def _grid(dm: Any, extra: dict[str, np.ndarray], n_act: int, pitch: float) -> ActuatorGrid:
    actmap = extra.get("ACTMAP")
    if actmap is not None:
        a = np.asarray(actmap)
        if a.ndim != 2 or a.dtype.kind not in "iu" or int((a >= 0).sum()) != n_act:
            raise TelemetryError(f"PO4AO ACTMAP: expected an integer grid with {n_act} valid cells, got {a.dtype} of "
                                 f"shape {a.shape}")
        flat = a.reshape(-1)
        cells = np.flatnonzero(flat >= 0)
        if not np.array_equal(np.sort(flat[cells]), np.arange(n_act)):
            raise TelemetryError(f"PO4AO ACTMAP: must number the {n_act} actuators 0..{n_act - 1} once each")
        index = np.empty(n_act, dtype=np.int64)
        index[flat[cells]] = cells
        return ActuatorGrid(a >= 0, index)
    coords = dm.actuator_coordinates
    if len(coords) != n_act or any(c.x is None or c.y is None for c in coords):
        raise TelemetryError(f"DeformableMirror '{dm.uid}' actuator_coordinates: need {n_act} x, y pairs, got "
                             f"{len(coords)}")
    return ActuatorGrid.from_positions(np.array([[c.x, c.y] for c in coords], dtype=float), pitch or None)


def _read_atmosphere(params: list[Any]) -> Atmosphere | None:
    if not params or not params[0].r0 or params[0].layers_height is None:
        return None
    atm = params[0]

    def row(image: Any, n: int) -> tuple[float, ...]:  # the first time instant of (t, layers)
        return (math.nan,) * n if image is None else tuple(map(float, np.atleast_2d(np.asarray(image.data, float))[0]))

    heights = row(atm.layers_height, 0)
    n = len(heights)
    l0 = row(atm.layers_l0, n)
    return Atmosphere(float(atm.r0[0]), l0[0] if l0 else math.nan, heights, row(atm.layers_relative_weight, n),
                      row(atm.layers_wind_speed, n), row(atm.layers_wind_direction, n),
                      float(atm.wavelength) if atm.wavelength is not None else 500e-9)
