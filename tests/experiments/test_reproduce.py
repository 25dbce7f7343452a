"""tools/reproduce.py end to end on tiny data: every model in Table 1, Table 3, figures, reuse,
the section of the results document."""
import dataclasses
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from zole.experiments import reproduce as rep
from zole.cli import UserError
from zole.training.zole_train import ZoleRun

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _tiny_preset(run: ZoleRun) -> ZoleRun:
    zole = dataclasses.replace(run.zole, iterations=2, batch_size=4, crop=(64, 64), val_every=2)
    return dataclasses.replace(run, zole=zole, image_size=(96, 128), num_target=4,
                               num_synthetic=4, num_val=2, threads=1, proxy_max_disparity=16)


@pytest.fixture
def tiny(monkeypatch, tiny_checkpoint, tmp_path):
    monkeypatch.setattr(rep, "cpu_preset", _tiny_preset)
    return rep.ReproduceConfig(out=str(tmp_path / "out"), checkpoint=tiny_checkpoint, num_test=2,
                               resolutions=("64", "96", "128"), device="cpu", progress=False)


def test_reproduce_writes_every_table_and_figure(tiny):
    results = rep.reproduce(tiny, ["test"])
    names = [rep.PRETRAINED, *rep.ADAPTATIONS.values(), *rep.CLASSICAL.values()]
    assert list(results["table1"]["target"]) == names + [rep.TRUTH]  # the true disparity's PSNR
    truth = results["table1"]["target"][rep.TRUTH]
    assert math.isfinite(truth["psnr"]) and math.isfinite(truth["ssim"]) and "3px" not in truth
    assert list(results["table1"]["synthetic"]) == names
    for split, columns in (("target", rep.TARGET_COLUMNS), ("synthetic", rep.SYNTHETIC_COLUMNS)):
        for name in names:
            for column in columns:
                assert math.isfinite(results["table1"][split][name][column]), (split, name, column)
    assert len(results["table1_last"]["target"]) == len(rep.ADAPTATIONS)
    assert list(results["table3"]) == list(results["table3_synthetic"]) == ["64x64", "96x96", "128x128"]
    assert all(len(h) == 2 for h in results["validation"].values())  # iterations 0 and 2
    text = open(os.path.join(tiny.out, "results.md")).read()
    for name in names:
        assert f"| {name} |" in text
    assert "## The paper's claims" in text and text.count("**") >= 6  # three verdicts
    for figure in ("validation_psnr.png", "comparison.png", "scale_diversity.png"):
        assert os.path.getsize(os.path.join(tiny.out, figure)) > 1000, figure
    assert json.load(open(os.path.join(tiny.out, "results.json")))["preset"] == "cpu"
    assert os.path.isfile(os.path.join(tiny.out, "config.json"))


def test_finished_runs_are_reused_and_other_settings_refused(tiny, monkeypatch):
    config = dataclasses.replace(tiny, modes=("zole-s",), classical=("sgbm",))
    rep.reproduce(config, ["test"])

    def no_training(*args, **kwargs):
        raise AssertionError("a finished run must be reused")

    monkeypatch.setattr(rep, "train_zole", no_training)
    again = rep.reproduce(config, ["test"])
    assert list(again["validation"]) == ["zole-s"]
    with pytest.raises(UserError, match="other settings"):
        rep.reproduce(dataclasses.replace(config, seed=1), ["test"])


def test_claims_are_judged_from_the_numbers():
    best = {"target": {rep.PRETRAINED: {"psnr": 20.0, "3px": 0.30},
                       "ZOLE-S": {"psnr": 20.5, "3px": 0.28},
                       "ZOLE": {"psnr": 21.0, "3px": 0.25}},
            "synthetic": {rep.PRETRAINED: {"epe": 2.0}, "DispNetC-80": {"epe": 1.5},
                          "ZOLE": {"epe": 1.8}, rep.CLASSICAL["sgbm"]: {"epe": 0.5}}}
    rising = {"a": {"3px": 0.3}, "b": {"3px": 0.2}, "c": {"3px": 0.25}}
    lines = rep._claims(best, rising)
    assert [line.count("**reproduced**") for line in lines] == [1, 1, 1]
    best["target"]["ZOLE"]["psnr"] = 19.0
    best["synthetic"]["ZOLE"]["epe"] = 1.0
    lines = rep._claims(best, {"a": {"3px": 0.1}, "b": {"3px": 0.2}, "c": {"3px": 0.3}})
    assert "**partly reproduced**" in lines[0]
    assert "**not reproduced**" in lines[1] and "**not reproduced**" in lines[2]
    assert "best is ZOLE (1.000), pretrained 2.000" in lines[1]
    best["synthetic"][rep.PRETRAINED]["epe"] = 0.8  # the start itself is best: said so
    line = rep._claims(best, rising)[1]
    assert "best is the pretrained model itself (0.800), DispNetC-80 1.500" in line
    best["synthetic"][rep.PRETRAINED]["epe"] = 2.0
    # DispNetC-80's final weights count on synthetic data; best.pt = start is said
    last = {"target": {"ZOLE (last.pt)": {"psnr": 18.0, "3px": 0.5}},
            "synthetic": {"DispNetC-80 (last.pt)": {"epe": 0.9}}}
    histories = {"zole": [{"iteration": 0, "psnr": 20.0, "best": True},
                          {"iteration": 60, "psnr": 19.0, "best": False}]}
    lines = rep._claims(best, rising, last, histories, {"a": {"3px": 0.3}, "b": {"3px": 0.1}})
    assert "best.pt is the pretrained model" in lines[0] and "18.000" in lines[0]
    assert "**reproduced**" in lines[1] and "DispNetC-80 (last.pt)" in lines[1]
    assert "synthetic-80 test split the lowest is at b" in lines[2]
    # the demo's row is no claim of the paper: said as such, judged by both figures
    demo = rep.ADAPTATIONS["zole-demo"]
    best["target"][demo] = {"psnr": 20.8, "3px": 0.26}  # beats pretrained and ZOLE-S, not ZOLE (19.0)
    best["target"]["ZOLE"]["3px"] = 0.20
    line = next(line for line in rep._claims(best, rising) if demo in line)
    assert line.startswith("- Not a claim of the paper")
    assert "higher PSNR against DispNetC (pretrained), ZOLE-S; not against ZOLE." in line
    best["target"][demo]["psnr"] = 19.5
    line = next(line for line in rep._claims(best, rising) if demo in line)
    assert "PSNR against none of them; not against DispNetC (pretrained), ZOLE-S, ZOLE." in line


def test_the_demo_row_is_zole_with_the_demo_presets_changes():
    base = rep.preset(rep.ReproduceConfig()).run
    run = rep._mode_run(base, "zole-demo", "OUT")
    assert run.zole.mode == "zole" and run.out == os.path.join("OUT", "runs", "zole-demo")
    assert (run.zole.pseudo_level, run.zole.target_scale, run.proxy_max_disparity) == ("sgbm", 4 / 3, 48)
    plain = rep._mode_run(base, "zole", "OUT")
    assert (plain.zole.pseudo_level, plain.zole.target_scale, plain.proxy_max_disparity) == ("zoomed", 1.0, 32)
    assert (run.zole.solver.lr, plain.zole.solver.lr) == (2.5e-5, 5e-5)
    assert (run.zole.synthetic_scale, plain.zole.synthetic_scale) == (4 / 3, 1.0)
    assert (run.num_val, run.zole.val_every) == (96, 120) and run.num_val != plain.num_val
    assert dataclasses.replace(run, zole=plain.zole, out=plain.out, proxy_max_disparity=32,
                               num_val=plain.num_val) == plain


def test_cli_help_and_user_error(tmp_path):
    tool = os.path.join(ROOT, "tools", "reproduce.py")
    shown = subprocess.run([sys.executable, tool, "--help"], capture_output=True, text=True, timeout=120)
    assert shown.returncode == 0 and "--preset" in shown.stdout
    bad = subprocess.run([sys.executable, tool, "--iterations", "0", "--out", str(tmp_path)],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and bad.stderr.strip().count("\n") == 0, bad.stderr


def test_presets_have_the_papers_sizes_and_flags_override_them():
    paper = rep.preset(rep.ReproduceConfig(preset="paper"))
    assert (paper.run.image_size, paper.run.num_target, paper.run.num_synthetic) == ((768, 768), 1900, 8000)
    assert (paper.num_test, paper.test_resolution) == (320, (1024, 1024))
    assert (paper.run.zole.iterations, paper.run.zole.batch_size, paper.run.zole.crop) == (10_000, 6, (640, 640))
    cpu = rep.preset(rep.ReproduceConfig(iterations=30, num_test=5, resolutions=("64",)))
    assert (cpu.run.zole.iterations, cpu.run.zole.val_every, cpu.num_test, cpu.resolutions) == (30, 30, 5, ("64",))
    assert cpu.run.image_size == (320, 320) and cpu.test_resolution == (427, 427)
    assert rep.preset(rep.ReproduceConfig()).num_test == 48  # the whole phone test split


def test_tables_replace_their_section_of_the_results_document(tiny, tmp_path):
    doc = tmp_path / "RESULTS.md"
    kept = "# Results\n\nby hand\n\n<!-- reproduce:paper:begin -->\npaper\n<!-- reproduce:paper:end -->\n"
    doc.write_text(kept + "\n<!-- reproduce:cpu:begin -->\nold\n<!-- reproduce:cpu:end -->\n\nend\n")
    config = dataclasses.replace(tiny, modes=("zole-s",), classical=("sgbm",), results_doc=str(doc))
    for _ in range(2):  # the second run (its training reused) replaces the first one's tables
        rep.reproduce(config, ["test"])
        text = doc.read_text()
        assert text.startswith(kept + "\n<!-- reproduce:cpu:begin -->\n## Zoom and Learn reproduced")
        assert text.endswith("<!-- reproduce:cpu:end -->\n\nend\n") and "old" not in text
        assert text.count("<!-- reproduce:cpu:begin -->") == 1 and "\n### Table 1" in text
        assert f"| {rep.ADAPTATIONS['zole-s']} |" in text
        assert f"`{os.path.join(tiny.out, 'comparison.png')}`" in text


def test_results_document_is_the_repositorys_only_for_the_preset_as_it_is(tmp_path):
    assert rep.results_document(rep.ReproduceConfig()) == (rep.RESULTS_DOC, "")
    assert rep.results_document(rep.ReproduceConfig(preset="paper", device="cuda", out="x"))[0] == rep.RESULTS_DOC
    document, why = rep.results_document(rep.ReproduceConfig(iterations=30, seed=1))
    assert document is None and why.startswith("--iterations, --seed differ")
    assert rep.results_document(rep.ReproduceConfig(results_doc="none"))[0] is None
    chosen = str(tmp_path / "notes.md")
    assert rep.results_document(rep.ReproduceConfig(iterations=30, results_doc=chosen))[0] == Path(chosen)
    assert "<!-- reproduce:cpu:begin -->" in rep.RESULTS_DOC.read_text()


def test_a_broken_results_document_is_refused_before_any_training(tiny, tmp_path, monkeypatch):
    doc = tmp_path / "RESULTS.md"
    doc.write_text("<!-- reproduce:cpu:begin -->\n")
    monkeypatch.setattr(rep, "train_zole", lambda *a, **k: pytest.fail("trained before the check"))
    with pytest.raises(UserError, match="--results-doc: .*reproduce:cpu:end"):
        rep.reproduce(dataclasses.replace(tiny, results_doc=str(doc)), ["test"])
    with pytest.raises(UserError, match="does not exist"):
        rep.reproduce(dataclasses.replace(tiny, results_doc=str(tmp_path / "no" / "R.md")), ["test"])
