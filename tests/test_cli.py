"""zole.cli: which errors end in one line (exit code 2) and which keep their traceback, and the
output checks every tool runs before its work."""
import errno
import os

import numpy as np
import pytest

from zole.cli import (UserError, check_writable_output, error_line, refuse_colliding_outputs,
                      refuse_overwriting_inputs, run_cli, same_path)
from zole.io import read_pfm


def _raising(error):
    def main(argv):
        raise error
    return main


def _exit(main, capsys):
    with pytest.raises(SystemExit) as exit_info:
        run_cli(main, [])
    return exit_info.value.code, capsys.readouterr().err.strip().splitlines()


@pytest.mark.parametrize("error, line", [
    (UserError("--count must be >= 1,\n got 0"), "error: --count must be >= 1, got 0"),
    (PermissionError(errno.EACCES, "Permission denied", "/out/d.pfm"),
     "error: /out/d.pfm: Permission denied"),
    (IsADirectoryError(errno.EISDIR, "Is a directory", "/out"), "error: /out: Is a directory"),
    (FileExistsError(errno.EEXIST, "File exists", "/runs/x"), "error: /runs/x: File exists"),
    (OSError(errno.EXDEV, "Invalid cross-device link", "/a", None, "/b"),
     "error: /a -> /b: Invalid cross-device link"),
    (FileNotFoundError("checkpoint not found: x.pt"), "error: checkpoint not found: x.pt"),
    (ModuleNotFoundError("No module named 'torch'", name="torch"),
     "error: torch is not installed, and this command needs it: pip install 'zole[train]'"),
])
def test_user_errors_are_one_line_with_exit_code_2(capsys, error, line):
    code, lines = _exit(_raising(error), capsys)
    assert code == 2 and len(lines) == 1 and lines[0].startswith(line), lines


def test_a_value_error_raised_by_zole_is_a_user_error(tmp_path, capsys):
    """zole's older modules raise ValueError for bad input: still one line."""
    (tmp_path / "bad.pfm").write_bytes(b"P5\n")

    def main(argv):
        read_pfm(tmp_path / "bad.pfm")  # UserError now; ValueError in the tool's own file too

    assert _exit(main, capsys)[0] == 2

    def tool_check(argv):
        raise ValueError("--bin must be > 0")  # a tool-level check in the tool's file

    assert _exit(tool_check, capsys) == (2, ["error: --bin must be > 0"])


@pytest.mark.parametrize("bug", [
    lambda: np.zeros(3) + np.zeros(4),          # ValueError of numpy, called from here: a bug
    lambda: int("x"),                           # ValueError of int(), called from here
    lambda: None.shape,                         # AttributeError
    lambda: [][1],                              # IndexError
    lambda: {}["key"],                          # KeyError
    lambda: len(3),                             # TypeError
    lambda: (_ for _ in ()).throw(RuntimeError("boom")),
    lambda: __import__("a_module_nobody_has"),  # not a module of the train extra
])
def test_bugs_keep_their_traceback(bug):
    def main(argv):
        bug()

    with pytest.raises(Exception) as info:
        run_cli(main, [])
    assert not isinstance(info.value, SystemExit)


def test_check_writable_output(tmp_path, monkeypatch):
    (tmp_path / "file.txt").write_text("x")
    assert check_writable_output(tmp_path / "new" / "deeper" / "d.pfm", "--output")
    assert check_writable_output(tmp_path / "out", "--output-dir", folder=True)
    assert check_writable_output(tmp_path / "file.txt", "--output")  # replaced: writable
    cases = [
        ((tmp_path, "--output"), f"--output {tmp_path} is a folder; give a file name"),
        ((tmp_path / "file.txt", "--output-dir", True), "file.txt is a file, not a folder"),
        ((tmp_path / "file.txt" / "d.pfm", "--output"), f"{tmp_path}/file.txt is a file"),
        ((tmp_path / "file.txt" / "sub", "--out", True), f"{tmp_path}/file.txt is a file"),
        (("", "--output"), "--output: give a path"),
    ]
    for args, message in cases:
        with pytest.raises(UserError, match=message.replace(".", r"\.")):
            check_writable_output(*args)
    # root may write anywhere: os.access is what the check asks
    monkeypatch.setattr(os, "access", lambda path, mode: False)
    with pytest.raises(UserError, match=r"permission denied \(cannot write in"):
        check_writable_output(tmp_path / "new.pfm", "--output")
    with pytest.raises(UserError, match=r"permission denied \(the file is not writable\)"):
        check_writable_output(tmp_path / "file.txt", "--output")
    with pytest.raises(UserError, match=r"permission denied \(the folder is not writable\)"):
        check_writable_output(tmp_path, "--output-dir", folder=True)


def test_outputs_never_resolve_to_inputs(tmp_path):
    source = tmp_path / "left.png"
    source.write_bytes(b"image")
    os.link(source, tmp_path / "hard.png")
    (tmp_path / "soft.png").symlink_to(source)
    for alias in (source, tmp_path / "hard.png", tmp_path / "soft.png",
                  tmp_path / "sub" / ".." / "left.png"):
        assert same_path(alias, source)
        with pytest.raises(UserError, match="is --left .*left.png: the output would overwrite"):
            refuse_overwriting_inputs([("--output", alias)], [("--left", source)])
    refuse_overwriting_inputs([("--output", tmp_path / "d.pfm")], [("--left", source)])
    with pytest.raises(UserError, match="--output and --colorize both write"):
        refuse_colliding_outputs([("--output", tmp_path / "d.png"),
                                  ("--colorize", tmp_path / "." / "d.png")])
    refuse_colliding_outputs([("--output", tmp_path / "d.pfm"), ("--colorize", None)])


def test_error_line_is_one_line():
    assert error_line(UserError("a\n\n  b ")) == "a b"
    assert error_line(OSError("plain")) == "plain"
