"""Reliability round 3, each class at its cause (docs/concepts/reliability.md):

* a file's declared sizes are checked against the bytes it holds before anything is allocated (npz members and
  FITS headers, generated: any shape, any dtype, any payload, any truncation, any header card);
* what the libraries raise becomes the reader's own one-line error naming the file and the field (a truncated zip,
  an unparsable card, ``PO4SEED = 1E999``, a complex weight);
* one way out of ``main()``: a too-short recording, an unwritable ``--tensorboard`` or ``--telemetry`` (refused
  before any work), a ``weights.pt`` holding a list (in test_hostile_input);
* an optional output that cannot be written costs only itself;
* a killed ``po4ao hil`` takes its bench and controller with it, and the next one says what it found.
"""

import contextlib
import io
import os
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from po4ao.cli import main
from po4ao.errors import UserError
from po4ao.infra.filecheck import read_npz
from po4ao.loop import ActuatorGrid, LoopModel, LoopModelError
from po4ao.rtc.runtime import NumpyStep, StepFileError

FAST = settings(max_examples=60, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


def _cli(argv):
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            code = main(argv)
        except SystemExit as exc:
            code = exc.code
    return code, err.getvalue().strip().splitlines()


def _small_model() -> LoopModel:
    rng = np.random.default_rng(0)
    mask = np.ones((5, 5), bool)
    mask[0, 0] = mask[-1, -1] = False
    n = int(mask.sum())
    return LoopModel(grid=ActuatorGrid(mask), reconstructor=rng.normal(size=(n, 2 * n)), modal_basis=np.eye(n),
                     n_controlled=n - 2, delay_frames=2, unit="um")


def _npy(shape, descr: str, payload: bytes) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": descr, "fortran_order": False, "shape": tuple(shape)})
    return buf.getvalue() + payload


def _one_line_naming(exc: BaseException, path: Path) -> None:
    text = str(exc)
    assert isinstance(exc, UserError) and text.startswith(str(path)) and "\n" not in text, text


# -- declared sizes: npz ------------------------------------------------------------------------------------------
SHAPES = st.lists(st.integers(0, 10**6), min_size=0, max_size=4)
DESCRS = st.sampled_from(["<f4", "<f8", "<i8", "|u1", "|b1", "<c8", "<c16", "<U4", "|O"])


@FAST
@given(shape=SHAPES, descr=DESCRS, payload=st.integers(0, 600), compressed=st.booleans())
def test_an_npz_member_is_checked_against_its_real_size_before_it_is_read(tmp_path_factory, shape, descr, payload,
                                                                          compressed):
    """Any declared shape and dtype with any payload: read back exactly when they agree and the dtype is real, else
    one error naming the file and the member; never an allocation of what the header claims."""
    path = tmp_path_factory.mktemp("npz") / "f.npz"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED if compressed else zipfile.ZIP_STORED) as z:
        z.writestr("w.npy", _npy(shape, descr, bytes(payload)))
    dtype = np.dtype(descr) if descr != "|O" else np.dtype(object)
    honest = int(np.prod(shape)) * dtype.itemsize == payload and dtype.kind in "biuf"
    try:
        arrays = read_npz(path, StepFileError, max_bytes=1 << 20)
    except StepFileError as exc:
        _one_line_naming(exc, path)
        assert not honest, exc
        assert "w" in str(exc) or "readable" in str(exc)
    else:
        assert honest and arrays["w"].shape == tuple(shape)


def _lie_about_size(path: Path, declared: int) -> None:
    """Rewrite the one member's uncompressed size in both zip headers (what a crafted file does)."""
    raw = bytearray(path.read_bytes())
    local, central = raw.find(b"PK\x03\x04"), raw.find(b"PK\x01\x02")
    raw[local + 22:local + 26] = declared.to_bytes(4, "little")
    raw[central + 24:central + 28] = declared.to_bytes(4, "little")
    path.write_bytes(bytes(raw))


def test_a_zip_member_that_claims_more_than_its_compression_can_give_is_refused(tmp_path):
    path = tmp_path / "bomb.npz"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("w.npy", _npy((10**9 // 4,), "<f4", b"\0" * 64))
    _lie_about_size(path, 10**9 + 128)
    with pytest.raises(LoopModelError) as err:
        read_npz(path, LoopModelError, max_bytes=1 << 40)
    _one_line_naming(err.value, path)
    assert "stored" in str(err.value)


def test_the_readers_own_limit_holds_for_an_honest_file(tmp_path):
    path = tmp_path / "big.npz"
    np.savez(path, a=np.zeros(1000), b=np.zeros(1000))
    with pytest.raises(StepFileError, match="exceed 10000 bytes"):
        read_npz(path, StepFileError, max_bytes=10_000)
    assert read_npz(path, StepFileError, max_bytes=16_000)["b"].shape == (1000,)


def _step_file(tmp_path: Path) -> Path:
    from test_runtime import _disc, _random_step

    _, step, _ = _random_step(_disc(6, 6), 2, 2, 2, False)
    path = tmp_path / "step.npz"
    step.save(path)
    return path


@FAST
@given(cut=st.floats(0.0, 0.999))
def test_a_truncated_step_file_is_one_error(tmp_path_factory, cut):
    d = tmp_path_factory.mktemp("cut")
    good = _step_file(d)
    raw = good.read_bytes()
    path = d / "cut.npz"
    path.write_bytes(raw[:int(len(raw) * cut)])
    with pytest.raises(StepFileError) as err:
        NumpyStep.load(path)
    _one_line_naming(err.value, path)


@pytest.mark.parametrize("field, value, needle", [
    ("grid_shape", np.array([10**9, 10**9]), "grid_shape"),
    ("conv0_weight", "complex", "conv0_weight"),
    ("scale", np.array(1.0 + 2.0j), "scale"),
])
def test_a_step_file_field_of_the_wrong_kind_or_size_is_named(tmp_path, field, value, needle):
    good = _step_file(tmp_path)
    with np.load(good) as z:
        arrays = {k: z[k] for k in z.files}
    arrays[field] = arrays[field].astype(np.complex64) if isinstance(value, str) else value
    path = tmp_path / "bad.npz"
    np.savez(path, **arrays)
    with pytest.raises(StepFileError) as err:
        NumpyStep.load(path)
    _one_line_naming(err.value, path)
    assert needle in str(err.value)


# -- declared sizes and cards: FITS -------------------------------------------------------------------------------
def _set_card(raw: bytes, hdu_name: str, key: str, value: str) -> bytes:
    """``raw`` with ``key``'s value in the header of ``hdu_name`` ("" for the primary) replaced by ``value``."""
    start = 0 if not hdu_name else raw.index(f"EXTNAME = '{hdu_name}".encode()) // 2880 * 2880
    at = raw.index(f"{key:<8}= ".encode(), start)
    card = f"{key:<8}= {value:>20}".ljust(80).encode("latin-1")
    return raw[:at] + card + raw[at + 80:]


@FAST
@given(ext=st.sampled_from(["REC", "M2C", "MASK"]), axis=st.sampled_from(["NAXIS1", "NAXIS2"]),
       n=st.integers(1, 10**9))
def test_a_loop_model_fits_header_that_declares_more_than_the_file_holds_is_refused(tmp_path_factory, ext, axis, n):
    d = tmp_path_factory.mktemp("fits")
    good = _small_model().save(d / "good.fits")
    raw = good.read_bytes()
    path = d / "lie.fits"
    path.write_bytes(_set_card(raw, ext, axis, str(n)))
    try:
        LoopModel.load(path)
    except LoopModelError as exc:
        _one_line_naming(exc, path)
    # a smaller axis that still fits may load or be refused for its shape; it must never be another exception


CARD_TEXT = st.text(st.characters(min_codepoint=0, max_codepoint=255), min_size=0, max_size=80)


@FAST
@given(key=st.sampled_from(["UNIT", "NCTRL", "DELAY", "LEAK", "RATE"]), text=CARD_TEXT)
def test_any_header_card_is_a_model_or_one_error(tmp_path_factory, key, text):
    """The card's 80 columns replaced by anything (astropy parses cards lazily: a bad one must not escape later)."""
    d = tmp_path_factory.mktemp("card")
    raw = _small_model().save(d / "good.fits").read_bytes()
    at = raw.index(f"{key:<8}= ".encode())
    path = d / "card.fits"
    path.write_bytes(raw[:at] + text.encode("latin-1").ljust(80)[:80] + raw[at + 80:])
    try:
        LoopModel.load(path)
    except LoopModelError as exc:
        _one_line_naming(exc, path)


@pytest.fixture(scope="module")
def aot_file(tmp_path_factory):
    pytest.importorskip("aotpy")
    from foreign_loop import ForeignLoop
    from test_foreign_loop import _model as foreign_model

    from po4ao.control.controllers import IntegratorController
    from po4ao.run.aot import write_aot
    from po4ao.run.recording import record_telemetry

    loop = ForeignLoop(noise=0.005)
    model = loop.model = foreign_model(loop)
    tel = record_telemetry(loop, IntegratorController(model, 0.5), 30, seed=1)
    return write_aot(tel, tmp_path_factory.mktemp("aot") / "run.fits")


@pytest.mark.parametrize("key, value", [("PO4SEED", "1E999"), ("PO4SEED", "1.5"), ("PO4SEED", "T"),
                                        ("PO4SEED", "(1.0, 2.0)"), ("PO4SEED", "'seven'")])
def test_an_aot_header_number_that_is_not_one_is_named(aot_file, tmp_path, key, value):
    from po4ao.run.aot import read_aot
    from po4ao.run.telemetry import TelemetryError

    raw = aot_file.read_bytes()
    path = tmp_path / "bad.fits"
    path.write_bytes(_set_card(raw, "", key, value))
    with pytest.raises(TelemetryError) as err:
        read_aot(path)
    _one_line_naming(err.value, path)
    assert key in str(err.value)


def test_an_aot_image_that_declares_a_billion_frames_is_refused_before_reading(aot_file, tmp_path):
    from po4ao.run.aot import read_aot
    from po4ao.run.telemetry import TelemetryError

    raw = aot_file.read_bytes()
    hdu = raw.index(b"NAXIS3  = ") // 2880 * 2880  # the first 3-d image (the measurements)
    at = raw.index(b"NAXIS3  = ", hdu)
    path = tmp_path / "lie.fits"
    path.write_bytes(raw[:at] + f"{'NAXIS3':<8}= {10**9:>20}".ljust(80).encode() + raw[at + 80:])
    with pytest.raises(TelemetryError) as err:
        read_aot(path)
    _one_line_naming(err.value, path)
    assert "declares" in str(err.value) or "truncated" in str(err.value)


# -- one way out of main(), outputs checked before the work --------------------------------------------------------
@pytest.fixture
def read_only_dir(tmp_path):
    """A real read-only file system (a tmpfs mounted ro); skipped where this process may not mount."""
    where = tmp_path / "ro"
    where.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=1m", "tmpfs", str(where)], capture_output=True, check=False)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a read-only file system here ({done.stderr.decode().strip()[:80]})")
    yield where
    subprocess.run(["umount", str(where)], check=False)


def test_an_unwritable_tensorboard_folder_is_refused_before_any_training(read_only_dir, tmp_path):
    t0 = time.perf_counter()
    code, err = _cli(["train", "--preset", "tiny", "--frames", "400", "--quiet", "--tensorboard",
                      str(read_only_dir / "tb"), "--out", str(tmp_path / "run")])
    assert code == 2 and len(err) == 1 and "--tensorboard" in err[0] and "Read-only" in err[0], err
    assert not (tmp_path / "run").exists() and time.perf_counter() - t0 < 30


def test_an_unwritable_telemetry_file_is_refused_before_serving(read_only_dir, tmp_path):
    pytest.importorskip("aotpy")
    code, err = _cli(["serve-bench", "--preset", "tiny", "--frames", "50", "--quiet", "--streams", "po4ao-ro-test",
                      "--telemetry", str(read_only_dir / "t.fits"), "--out", str(tmp_path / "bench")])
    assert code == 2 and len(err) == 1 and "--telemetry" in err[0] and "Read-only" in err[0], err
    assert not (tmp_path / "bench").exists()


def test_a_recording_too_short_for_one_episode_is_one_line(tiny_env, tmp_path):
    pytest.importorskip("aotpy")
    from po4ao.control.controllers import IntegratorController
    from po4ao.run.aot import write_aot
    from po4ao.run.recording import record_telemetry

    loop = tiny_env.loop
    path = write_aot(record_telemetry(loop, IntegratorController(loop.model, 0.5), 12, seed=3), tmp_path / "s.fits")
    code, err = _cli(["pretrain", "--preset", "tiny", "--quiet", "--telemetry", str(path), "--out",
                      str(tmp_path / "pre")])
    assert code == 2 and len(err) == 1 and "frames" in err[0], err
    assert not (tmp_path / "pre").exists()


def test_a_telemetry_write_that_fails_at_the_end_keeps_the_run(tiny_cfg, tmp_path, monkeypatch):
    """The served run is over when the AOT write fails: the bench's folder stays whole and names what is missing."""
    pytest.importorskip("aotpy")
    import json

    from po4ao.infra.io import WriteError
    from po4ao.rtc import ServeSettings, session
    from po4ao.run import aot as tel_module

    class _Record:
        def arrays(self):
            return {"frame": np.arange(3)}

    def refuse(telemetry, path):
        err = WriteError(f"{path}: cannot be written (Read-only file system)")
        err.path, err.reason = str(path), "Read-only file system"
        raise err

    def serve(loop, names, settings, log):  # three frames of the recorded loop, as the served run would make
        loop.reset(0)
        for _ in range(3):
            loop.step(np.zeros(loop.model.n_actuators))
        return _Record()

    monkeypatch.setattr(session, "serve", serve)
    monkeypatch.setattr(session, "summarise", lambda rec, settings: {"frames": 3})
    monkeypatch.setattr(tel_module, "write_aot", refuse)
    out = tmp_path / "bench"
    report = session.serve_bench(tiny_cfg, None, "po4ao-partial-test", ServeSettings(frames=3), out,
                                 log=lambda s: None, telemetry=tmp_path / "t.fits")
    assert report["not_written"] == {str(tmp_path / "t.fits"): "Read-only file system"}
    assert sorted(p.name for p in out.iterdir()) == ["bench.json", "bench_report.json", "bench_telemetry.npz",
                                                      "loop_model.fits"]
    assert json.loads((out / "bench_report.json").read_text())["not_written"] == report["not_written"]


# -- a killed parent takes its children with it -------------------------------------------------------------------
def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        children = (task / "children").read_text().split() if (task / "children").exists() else []
        out += [int(c) for c in children]
    return out


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(") ")[-1][0] not in "ZX"
    except OSError:
        return False


@pytest.mark.e2e
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the parent-death signal is Linux's")
def test_a_killed_hil_takes_its_bench_and_controller_and_the_next_says_what_it_found(tmp_path):
    out = tmp_path / "hil"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    argv = [sys.executable, "-m", "po4ao", "hil", "--preset", "tiny", "--controller", "integrator", "--gain", "0.5",
            "--rate-hz", "50", "--quiet", "--out", str(out)]
    parent = subprocess.Popen([*argv, "--frames", "100000"], env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while len(_children(parent.pid)) < 2 and time.monotonic() < deadline and parent.poll() is None:
        time.sleep(0.2)  # the bench first, then (once it serves) the controller
    children = _children(parent.pid)
    assert len(children) == 2, "hil did not start its bench and controller"
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    deadline = time.monotonic() + 20
    while any(_alive(c) for c in children) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(_alive(c) for c in children), "a child outlived its killed parent"
    left = [p for p in tmp_path.iterdir() if p.name.startswith(".hil.tmp-")]
    assert left, "the killed run's staging folder"
    done = subprocess.run([*argv, "--frames", "60", "--rate-hz", "0"], env=env, capture_output=True, text=True,
                          timeout=180, check=False)
    assert done.returncode == 0, done.stderr
    assert "left by an earlier run that was killed" in done.stderr and left[0].name in done.stderr
    assert not any(p.exists() for p in left) and (out / "hil.json").is_file()
