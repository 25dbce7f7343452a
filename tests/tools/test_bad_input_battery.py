"""Bad input to every tool: exit code 2, one line on stderr naming the flag or the file, and
the inputs left exactly as they were.

Each group runs in one new interpreter (a driver that runs every case as ``python tools/X.py
ARGS`` would: ``runpy`` with ``run_name="__main__"``, stdout and stderr captured per case), so
that the battery pays the torch import once, not once per case. The torch-free group
(tools/infer_onnx.py) runs where the modules of the ``train`` extra cannot be imported.
"""
import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from zole.models import build_model
from zole.onnx.export import export_onnx

TOOLS = Path(__file__).resolve().parents[2] / "tools"

_DRIVER = r"""
import contextlib, io, json, runpy, sys
results = []
for tool, argv in json.load(sys.stdin):
    out, err = io.StringIO(), io.StringIO()
    sys.argv = [tool] + argv
    code = 0
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            runpy.run_path(tool, run_name="__main__")
        except SystemExit as stop:
            code = stop.code if isinstance(stop.code, int) else 1
        except BaseException as error:  # a traceback: reported, the battery goes on
            import traceback
            traceback.print_exc(file=err)
            code = "traceback"
    results.append({"code": code, "stderr": err.getvalue(), "stdout": out.getvalue()})
print(json.dumps(results))
"""


def _digest(folder: Path):
    return {str(path): hashlib.sha256(path.read_bytes()).hexdigest()
            for path in sorted(folder.rglob("*")) if path.is_file()}


def _run_battery(cases, env):
    """Run ``cases`` ((tool, argv, expected text, paths that must not appear)) in one driver."""
    payload = json.dumps([[str(TOOLS / tool), [str(a) for a in argv]]
                          for tool, argv, _, _ in cases])
    result = subprocess.run([sys.executable, "-c", _DRIVER], input=payload, capture_output=True,
                            text=True, timeout=300, env=env)
    assert result.returncode == 0, result.stderr
    outcomes = json.loads(result.stdout.strip().splitlines()[-1])
    failures = []
    for (tool, argv, expected, absent), outcome in zip(cases, outcomes):
        lines = outcome["stderr"].strip().splitlines()
        ok = (outcome["code"] == 2 and len(lines) == 1 and "error: " in lines[0]
              and expected in lines[0] and not any(Path(p).exists() for p in absent))
        if not ok:
            failures.append(f"{tool} {' '.join(map(str, argv))}: exit {outcome['code']}, "
                            f"expected {expected!r} in one line, got {lines}")
    assert not failures, "\n".join(failures)


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """IN/: every input of the battery (images, a checkpoint, an ONNX model, a folder dataset);
    the cases write (or would write) only to OUT/."""
    base = tmp_path_factory.mktemp("battery")
    inputs, out = base / "IN", base / "OUT"
    for sub in ("L", "R", "tiny", "twins/left", "twins/right", "data/left", "data/right",
                "data/disp", "run"):
        (inputs / sub).mkdir(parents=True)
    out.mkdir()
    rng = np.random.default_rng(0)
    image = cv2.resize(rng.integers(0, 256, (22, 32, 3), dtype=np.uint8), (96, 64))
    for path in ("L/a.png", "R/a.png", "twins/left/a.png", "twins/left/a.PNG",
                 "twins/right/a.png", "data/left/p.png", "data/right/p.png"):
        cv2.imwrite(str(inputs / path), image)
    for path in ("tiny/t_L.png", "tiny/t_R.png"):
        cv2.imwrite(str(inputs / path), image[:8, :8])
    np.save(inputs / "data" / "disp" / "p.npy", np.full((64, 96), 3.0, np.float32))
    (inputs / "notes.txt").write_text("not a folder")
    # a run folder (its files are inputs too: a refused run must leave them as they were)
    (inputs / "run" / "log.jsonl").write_text('{"iteration": 1, "loss": 1.0}\n')
    (inputs / "run" / "last.pt").write_bytes(b"not a checkpoint")
    torch.manual_seed(0)
    model = build_model("DispNetC", width=0.125).eval()
    export_onnx(model, inputs / "m.onnx")
    from zole.checkpoint import save_checkpoint

    save_checkpoint(inputs / "m.pt", model, {"source": "battery", "training": "none"})
    return inputs, out


def test_infer_onnx_without_the_training_extra(inputs, no_training_extra):
    i, out = inputs
    model = ["--model", i / "m.onnx"]
    folders = model + ["--left-dir", i / "L", "--right-dir", i / "R"]
    one = model + ["--left", i / "L" / "a.png", "--right", i / "R" / "a.png"]
    cases = [
        ("infer_onnx.py", folders + ["--output-dir", i / "L", "--format", "png"],
         f"--output-dir {i / 'L'} is an input folder", []),
        ("infer_onnx.py", folders + ["--output-dir", out / "d", "--colorize-dir", i / "R"],
         f"--colorize-dir {i / 'R'} is an input folder", [out / "d"]),
        ("infer_onnx.py", one + ["--output", i / "L" / "a.png"],
         f"--output {i / 'L' / 'a.png'} is --left", []),
        ("infer_onnx.py", one + ["--output", out], f"--output {out} is a folder", []),
        ("infer_onnx.py", one + ["--output", i / "notes.txt" / "d.pfm"],
         f"{i / 'notes.txt'} is a file, not a folder", []),
        ("infer_onnx.py", one + ["--output", out / "d.pfm", "--zoom", "0"], "--zoom", []),
        ("infer_onnx.py", ["--model", i / "absent.onnx", "--left", i / "L" / "a.png", "--right",
                           i / "R" / "a.png", "--output", out / "d.pfm"],
         f"ONNX model not found: {i / 'absent.onnx'}", [out / "d.pfm"]),
        ("infer_onnx.py", model + ["--left", i / "tiny" / "t_L.png", "--right",
                                   i / "tiny" / "t_R.png", "--output", out / "t.pfm"],
         f"{i / 'tiny' / 't_L.png'}: the images are 8x8", [out / "t.pfm"]),
        ("infer_onnx.py", model + ["--pairs-dir", i / "twins", "--output-dir", out / "tw"],
         "a.PNG and a.png have the same name", [out / "tw"]),
        ("infer_onnx.py", one + ["--output", out / "d.pfm", "--output-dir", out],
         "give either --left, --right and --output", [out / "d.pfm"]),
    ]
    before = _digest(i)
    _run_battery(cases, no_training_extra)
    assert _digest(i) == before


def test_the_torch_tools(inputs):
    i, out = inputs
    checkpoint, missing = i / "m.pt", i / "absent.pt"
    data = ["--dataset", "folder", "--root", i / "data"]
    cases = [
        ("export_onnx.py", ["--checkpoint", checkpoint, "--output", checkpoint],
         f"--output {checkpoint} is --checkpoint", []),
        ("export_onnx.py", ["--checkpoint", checkpoint, "--output", out],
         f"--output {out} is a folder", []),
        ("export_onnx.py", ["--checkpoint", missing, "--output", out / "m.onnx"],
         f"checkpoint not found: {missing}", [out / "m.onnx"]),
        ("export_onnx.py", ["--checkpoint", checkpoint, "--output", out / "s.onnx",
                            "--height", "8", "--width", "8"], "--height 8 --width 8",
         [out / "s.onnx"]),
        ("evaluate.py", ["--baseline", "sgbm", "--output", i / "notes.txt"],
         f"--output {i / 'notes.txt'} is a file, not a folder", []),
        ("evaluate.py", ["--baseline", "sgbm", *data, "--save-disparity", i / "data" / "disp"],
         f"--save-disparity {i / 'data' / 'disp'} is inside --root", []),
        ("evaluate.py", ["--checkpoint", missing, *data], f"{missing}: no such checkpoint", []),
        ("evaluate.py", ["--model", i / "absent.onnx", *data], "ONNX model not found", []),
        ("evaluate.py", ["--baseline", "sgbm", "--batch-size", "0", *data], "--batch-size", []),
        ("convert_checkpoint.py", [missing, out / "c.pt"], f"{missing}: no such checkpoint",
         [out / "c.pt"]),
        ("convert_checkpoint.py", [checkpoint, out], f"{out}: unknown checkpoint extension", []),
        ("pretrain.py", ["--device", "cuda", "--out", out / "pre"], "--device cuda",
         [out / "pre"]),
        ("pretrain.py", ["--device", "bogus", "--out", out / "pre"], "--device bogus: not a device",
         [out / "pre"]),
        ("pretrain.py", ["--iterations", "-1", "--out", out / "pre"], "--iterations must be >= 1",
         [out / "pre"]),
        ("pretrain.py", ["--batch-size", "0", "--out", out / "pre"], "--batch-size must be >= 1",
         [out / "pre"]),
        ("pretrain.py", ["--out", i / "notes.txt"], f"--out {i / 'notes.txt'} is a file, not a folder",
         []),
        ("pretrain.py", ["--out", i / "run"], f"--out {i / 'run'} already holds a run (last.pt, "
         "log.jsonl): continue it with --resume, or start it afresh with --overwrite", []),
        ("pretrain.py", ["--out", i / "run", "--resume"], f"{i / 'run' / 'last.pt'}: not a readable",
         []),
        ("train_zole.py", ["--out", i / "notes.txt"], f"--out {i / 'notes.txt'} is a file, not a folder",
         []),
        ("train_zole.py", ["--target-fraction", "2", "--out", out / "zole"],
         "--target-fraction must be a number with 0 < F < 1, got 2.0", [out / "zole"]),
        ("train_zole.py", ["--iterations", "-3", "--out", out / "zole"], "--iterations must be >= 1",
         [out / "zole"]),
        ("train_zole.py", ["--zoom", "0", "--out", out / "zole"], "--zoom must be > 0",
         [out / "zole"]),
        ("train_zole.py", ["--resume", "--overwrite", "--out", out / "zole"],
         "--resume and --overwrite", [out / "zole"]),
        ("train_zole.py", ["--resume", "--out", out / "zole"],
         f"--resume: {out / 'zole' / 'last.pt'} does not exist", [out / "zole"]),
        ("train_zole.py", ["--out", i / "run"], f"--out {i / 'run'} already holds a run", []),
        ("make_pairs.py", ["--count", "0", "--output", out / "pairs"], "--count",
         [out / "pairs"]),
        ("make_pairs.py", ["--count", "1", "--output", i / "notes.txt"],
         f"{i / 'notes.txt'}", []),
        ("check_premise.py", ["--zooms", "0", "--output", out / "premise"], "--zooms",
         [out / "premise"]),
    ]
    before = _digest(i)
    env = dict(os.environ, CUDA_VISIBLE_DEVICES="")  # --device cuda fails on every machine
    _run_battery(cases, env)
    assert _digest(i) == before
