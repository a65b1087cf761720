"""User mistakes: one clear line on stderr naming the file, exit code 2, no traceback, nothing written."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from annotator.cli import main


def _run_cli(*args):
    return subprocess.run([sys.executable, "-m", "annotator", *args], capture_output=True, text=True, timeout=120)


def _assert_one_line_error(capsys, code, path, problem):
    out = capsys.readouterr()
    assert code == 2
    lines = out.err.strip().splitlines()
    assert len(lines) == 1, out.err
    assert "Traceback" not in out.err and str(path) in lines[0] and problem in lines[0], lines[0]


def _scan(tmp_path, n=100, name="s.bin"):
    pts = np.random.default_rng(0).uniform(-20, 20, (n, 4)).astype(np.float32)
    path = tmp_path / name
    pts.tofile(path)
    return path


def test_truncated_bin(tmp_path, capsys):
    path = _scan(tmp_path)
    path.write_bytes(path.read_bytes()[:-6])
    _assert_one_line_error(capsys, main(["info", str(path)]), path, "not a multiple of 16")


def test_label_length_mismatch(tmp_path, capsys):
    path = _scan(tmp_path)
    np.zeros(99, np.uint32).tofile(tmp_path / "s.label")
    _assert_one_line_error(capsys, main(["info", str(path)]), tmp_path / "s.label", "99 labels but its scan has 100")


def test_nan_coordinates(tmp_path, capsys):
    pts = np.ones((10, 4), np.float32)
    pts[3, 1] = np.nan
    path = tmp_path / "nan.bin"
    pts.tofile(path)
    _assert_one_line_error(capsys, main(["info", str(path)]), path, "NaN/inf coordinates")


def test_empty_file(tmp_path, capsys):
    path = tmp_path / "empty.bin"
    path.touch()
    _assert_one_line_error(capsys, main(["info", str(path)]), path, "empty")


def test_unknown_extension(tmp_path, capsys):
    path = tmp_path / "scan.xyz"
    path.write_text("1 2 3\n")
    _assert_one_line_error(capsys, main(["info", str(path)]), path, "unknown scan extension")


def test_missing_path(tmp_path, capsys):
    path = tmp_path / "nope.bin"
    _assert_one_line_error(capsys, main(["info", str(path)]), path, "no such file")


def test_all_invalid_scan(tmp_path, capsys):
    path = tmp_path / "zeros.bin"
    np.zeros((64, 4), np.float32).tofile(path)
    _assert_one_line_error(capsys, main(["info", str(path)]), path, "no valid points")


def test_bad_sensor_profile(tmp_path, capsys):
    path = _scan(tmp_path)
    prof = tmp_path / "p.json"
    prof.write_text('{"name": "x", "rows": 64}')
    _assert_one_line_error(capsys, main(["info", str(path), "--sensor", str(prof)]), prof, "missing field")


def test_eval_length_mismatch_writes_nothing(tmp_path, capsys):
    a, b = tmp_path / "a.label", tmp_path / "b.label"
    np.zeros(5, np.uint32).tofile(a)
    np.zeros(6, np.uint32).tofile(b)
    _assert_one_line_error(capsys, main(["eval", str(a), str(b)]), a, "has 5 labels")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.label", "b.label"]


def test_console_script_has_no_traceback(tmp_path):
    path = tmp_path / "t.bin"
    path.write_bytes(b"\0" * 17)
    proc = _run_cli("info", str(path))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.strip().startswith("annotator: error: ") and str(path) in proc.stderr


@pytest.mark.parametrize("cmd", [["--help"], ["info", "--help"], ["eval", "--help"]])
def test_help(cmd):
    proc = _run_cli(*cmd)
    assert proc.returncode == 0 and "usage" in proc.stdout


def test_serve_refuses_a_bad_cache_cap_at_start(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("ANNOTATOR_EMBEDDING_CACHE_MB", "lots")
    code = main(["serve", str(_scan(tmp_path)), "--port", "0"])
    out = capsys.readouterr()
    assert code == 2 and "ANNOTATOR_EMBEDDING_CACHE_MB" in out.err and "Traceback" not in out.err
