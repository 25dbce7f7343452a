"""The Trainer and its output folder on a toy step: SIGTERM, the NaN guard, the lock, stale
saves and logs, and the settings a --resume may change."""
import json
import os
import signal
import subprocess
import sys

import pytest
import torch

from zole.checkpoint import read_checkpoint
from zole.cli import UserError
from zole.models import build_model
from zole.training.engine import (LOCK_FILE, RESUMABLE, RunFolder, Trainer, TrainingDiverged,
                                  WeightAverage, build_optimizer, cosine_learning_rate,
                                  recipe_differences, rewrite_log)
from zole.config import AdamConfig


def _trainer(out, step=None, iterations=6, **kwargs):
    """A width-0.125 DispNetC trained on a toy loss (no forward pass): fast, and its
    checkpoints are real zole checkpoints."""
    torch.manual_seed(0)
    model = build_model("DispNetC", 0.125)
    optimizer = build_optimizer(model, AdamConfig(lr=1e-3))
    weight = model.conv1.weight

    def toy(iteration):
        return {"loss": (weight - 0.1).square().mean()}

    kwargs.setdefault("checkpoint_every", 2)
    trainer = Trainer(model, optimizer, step or toy, str(out), iterations, lambda it: 1e-3,
                      progress=False, **kwargs)
    return trainer, model


def test_sigterm_saves_last_pt_and_reports_143(tmp_path):
    trainer, model = _trainer(tmp_path)
    weight = model.conv1.weight

    def step(iteration):
        if iteration == 2:
            os.kill(os.getpid(), signal.SIGTERM)  # arrives mid-iteration: the iteration finishes
        return {"loss": (weight - 0.1).square().mean()}

    trainer.step = step
    result = trainer.run()
    assert result.stopped_early and result.iteration == 3
    assert result.stop_signal == signal.SIGTERM and result.exit_code == 143
    assert read_checkpoint(tmp_path / "last.pt")["training_state"]["iteration"] == 3
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # the handler is given back
    stopped = _trainer(tmp_path / "b")[0].run(stop_after=1)
    assert stopped.exit_code == 130 and _trainer(tmp_path / "c")[0].run().exit_code == 0


def test_weights_that_become_nan_are_never_saved(tmp_path):
    trainer, model = _trainer(tmp_path)
    weight = model.conv1.weight

    def step(iteration):
        loss = (weight - 0.1).square().mean()
        return {"loss": loss * float("inf") if iteration == 3 else loss}  # finite? no: inf

    trainer.step = step
    with pytest.raises(TrainingDiverged) as error:
        trainer.run()
    message = str(error.value)
    assert message.startswith("training diverged at iteration 3: the loss became NaN or inf")
    assert f"the last good checkpoint, {tmp_path / 'last.pt'} (iteration 2), is kept" in message
    saved = read_checkpoint(tmp_path / "last.pt")
    assert saved["training_state"]["iteration"] == 2

    # a finite loss whose gradient is not (sqrt at 0): the step makes the weights NaN; caught
    # after the step, nothing saved
    trainer, model = _trainer(tmp_path / "weights")
    weight = model.conv1.weight

    def explodes(iteration):
        loss = (weight - 0.1).square().mean()
        if iteration == 1:
            first = weight.flatten()[0]
            loss = loss + (first - first.detach()).abs().sqrt()
        return {"loss": loss}

    trainer.step = explodes
    with pytest.raises(TrainingDiverged, match="iteration 1: the weights .* no checkpoint was saved"):
        trainer.run()
    assert not (tmp_path / "weights" / "last.pt").exists()
    assert all(torch.isfinite(v).all() for v in read_checkpoint(tmp_path / "last.pt")["state_dict"].values())


def test_a_step_can_say_what_diverged(tmp_path):
    trainer, model = _trainer(tmp_path)

    def step(iteration):
        return {"loss": model.conv1.weight.sum() * float("nan"), "diverged": "the pseudo ground truth"}

    trainer.step = step
    with pytest.raises(TrainingDiverged, match="iteration 0: the pseudo ground truth became NaN or inf"):
        trainer.run()


def _files(folder):
    return {name: (folder / name).read_bytes() for name in sorted(os.listdir(folder))}


def test_a_run_folder_refuses_to_mix_runs(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    for name, text in (("last.pt", "old weights"), ("log.jsonl", '{"iteration": 1}\n'),
                       ("notes.md", "mine")):
        (out / name).write_text(text)
    before = _files(out)
    with pytest.raises(UserError, match=r"already holds a run \(last.pt, log.jsonl\): continue it "
                                        r"with --resume, or start it afresh with --overwrite"):
        RunFolder(out).__enter__()
    assert _files(out) == before  # the lock is gone too
    with pytest.raises(UserError, match="--resume and --overwrite"):
        RunFolder(out, resume=True, overwrite=True)
    with pytest.raises(UserError, match=f"--resume: {tmp_path / 'new' / 'last.pt'} does not exist"):
        RunFolder(tmp_path / "new", resume=True).__enter__()
    assert not (tmp_path / "new").exists()  # made for the lock, removed: nothing was written
    with pytest.raises(UserError, match="is a file, not a folder"):
        RunFolder(out / "notes.md")
    with RunFolder(out, overwrite=True) as folder:
        assert _files(out).keys() == before.keys() | {LOCK_FILE}  # nothing deleted before begin
        folder.begin()
        assert sorted(os.listdir(out)) == sorted([LOCK_FILE, "notes.md"])
    assert os.listdir(out) == ["notes.md"]


def test_the_lock_keeps_a_second_trainer_out_and_a_stale_one_is_taken_over(tmp_path):
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (tmp_path / LOCK_FILE).write_text(f"{sleeper.pid}\n")
        with pytest.raises(UserError, match=f"in use by another trainer \\(pid {sleeper.pid};"):
            RunFolder(tmp_path).__enter__()
        assert (tmp_path / LOCK_FILE).read_text() == f"{sleeper.pid}\n"
    finally:
        sleeper.kill()
        sleeper.wait()
    with RunFolder(tmp_path):  # its process is gone: a stale lock
        assert (tmp_path / LOCK_FILE).read_text() == f"{os.getpid()}\n"
        with pytest.raises(UserError, match="in use by another trainer"):
            RunFolder(tmp_path).__enter__()  # held (by this very process)
        assert (tmp_path / LOCK_FILE).exists()
    assert not (tmp_path / LOCK_FILE).exists()


def test_killed_saves_leave_no_temporaries(tmp_path):
    for name in (".last.pt.4242.0a1b2c3d.tmp", ".best.pt.7.ffffffff.tmp", ".log.jsonl.9.00.tmp"):
        (tmp_path / name).write_bytes(b"half a checkpoint")
    (tmp_path / ".mine.2.ab.tmp").write_text("not a run file")
    with RunFolder(tmp_path):
        pass
    assert os.listdir(tmp_path) == [".mine.2.ab.tmp"]


def test_rewrite_log_keeps_one_row_per_iteration_up_to_the_checkpoint(tmp_path):
    path = tmp_path / "log.jsonl"
    rows = [{"iteration": i, "run": 1} for i in (1, 2, 3, 4)] + [{"iteration": i, "run": 2} for i in (3, 4, 5)]
    path.write_text("".join(json.dumps(r) + "\n" for r in rows) + '{"iteration": 6, "lo')
    rewrite_log(str(path), 4)
    kept = [json.loads(line) for line in path.read_text().splitlines()]
    assert kept == [{"iteration": 1, "run": 1}, {"iteration": 2, "run": 1},
                    {"iteration": 3, "run": 2}, {"iteration": 4, "run": 2}]
    assert os.listdir(tmp_path) == ["log.jsonl"]


def test_resume_cuts_the_logs_back_to_the_checkpoint(tmp_path):
    trainer, _ = _trainer(tmp_path, iterations=4, checkpoint_every=100)
    trainer.run(stop_after=3)  # last.pt at 3
    with open(tmp_path / "log.jsonl", "a") as handle:  # what a kill after the save leaves
        handle.write('{"iteration": 4, "loss": 1.0}\n{"iteration": 5, "lo')
    trainer, _ = _trainer(tmp_path, iterations=5)
    trainer.resume()
    trainer.run()
    iterations = [json.loads(line)["iteration"] for line in open(tmp_path / "log.jsonl")]
    assert iterations == [1, 2, 3, 4, 5]


def test_the_weight_average_follows_its_recursion_and_swaps_in_and_out():
    model = torch.nn.Linear(2, 1)
    with torch.no_grad():
        model.weight.fill_(1.0)
    average = WeightAverage(model, 0.5)
    expected = torch.ones(1, 2)  # started from the weights it was made with
    for value in (3.0, 5.0):
        with torch.no_grad():
            model.weight.fill_(value)
        average.update()
        expected = 0.5 * expected + 0.5 * value
    assert torch.allclose(average.weights["weight"], expected)  # 1 -> 2 -> 3.5
    with average.swapped_in():
        assert torch.allclose(model.weight, torch.full((1, 2), 3.5))
    assert torch.equal(model.weight, torch.full((1, 2), 5.0))  # the trained weights are back
    for decay in (0.0, 1.0, float("nan")):
        with pytest.raises(ValueError, match="decay must be in"):
            WeightAverage(model, decay)


def test_validation_and_best_pt_read_the_weight_average(tmp_path):
    trainer, model = _trainer(tmp_path, iterations=4, average=0.5)
    start = model.conv1.weight.detach().clone()
    seen = []  # the weights each validation sees; its PSNR falls, so best.pt is iteration 0's
    trainer.validate = lambda: seen.append(model.conv1.weight.detach().clone()) or {"psnr": -len(seen)}
    trainer.val_every, trainer.best_key = 2, "psnr"
    trained, expected = [], start.clone()
    step = trainer.step

    def recording(iteration):
        if iteration:  # the previous iteration's optimizer step is done
            trained.append(model.conv1.weight.detach().clone())
        return step(iteration)

    trainer.step = recording
    trainer.run()
    trained.append(model.conv1.weight.detach().clone())
    averages = []
    for weight in trained:
        expected = 0.5 * expected + 0.5 * weight
        averages.append(expected)
    assert torch.equal(seen[0], start)  # iteration 0: the average is the start
    assert torch.allclose(seen[1], averages[1]) and torch.allclose(seen[2], averages[3])
    assert not torch.allclose(seen[2], trained[3])  # not the trained weights
    best = read_checkpoint(tmp_path / "best.pt")  # psnr -1 at iteration 0 is the best
    assert torch.equal(best["state_dict"]["conv1.weight"], start)
    last = read_checkpoint(tmp_path / "last.pt")
    assert torch.equal(last["state_dict"]["conv1.weight"], trained[3])  # last.pt: trained
    assert torch.allclose(last["training_state"]["average"]["weights"]["conv1.weight"], averages[3])
    assert last["metadata"]["weight_average"] == 0.5


def test_a_resumed_run_continues_its_weight_average_exactly(tmp_path):
    whole, _ = _trainer(tmp_path / "whole", iterations=5, average=0.8)
    whole.run()
    parted, _ = _trainer(tmp_path / "parted", iterations=5, average=0.8, checkpoint_every=100)
    parted.run(stop_after=3)
    resumed, _ = _trainer(tmp_path / "parted", iterations=5, average=0.8)
    resumed.resume()
    resumed.run()
    a, b = (read_checkpoint(path / "last.pt")["training_state"]["average"]["weights"]
            for path in (tmp_path / "whole", tmp_path / "parted"))
    assert all(torch.allclose(a[name], b[name], atol=1e-7) for name in a)
    plain, _ = _trainer(tmp_path / "plain", iterations=5)
    plain.run(stop_after=2)
    averaged, _ = _trainer(tmp_path / "plain", iterations=5, average=0.8)
    with pytest.raises(UserError, match="holds no weight average"):
        averaged.resume()


def test_recipe_differences_name_the_flags_and_allow_the_schedule():
    saved = {"recipe": {"batch_size": 4, "iterations": 6000, "lr_steps": [3000, 4000],
                        "solver": {"lr": 4e-4}}, "val_every": 1000, "threads": 1, "device": "cpu",
             "width": 0.25, "out": "runs/a", "resume": False}
    schedule = json.loads(json.dumps(saved))
    schedule["recipe"].update(iterations=4400, lr_steps=[4000, 4200])
    schedule.update(val_every=200, threads=2, device="cuda", out="runs/b", resume=True, overwrite=False)
    assert recipe_differences(saved, schedule, RESUMABLE) == []
    changed = json.loads(json.dumps(saved))
    changed["recipe"].update(batch_size=8, lr_steps=[1, 2], solver={"lr": 1e-3})
    changed["new_field"] = 3  # a setting the run did not record: not compared
    assert recipe_differences(saved, changed, RESUMABLE) == [
        "--batch-size 4 (the run) vs 8 (now)", "--lr 0.0004 (the run) vs 0.001 (now)"]
    # with the run type's defaults, a setting the run did not record is what it ran with: its
    # default (a new field's default keeps the behaviour from before it)
    defaults = {"recipe": {"batch_size": 4}, "new_field": 0, "width": 1.0}
    assert recipe_differences(saved, changed, RESUMABLE, defaults) == [
        "--batch-size 4 (the run) vs 8 (now)", "--lr 0.0004 (the run) vs 0.001 (now)",
        "--new-field 0 (the run) vs 3 (now)"]
    changed["new_field"] = 0  # asked at its default: the run did that
    assert recipe_differences(saved, changed, RESUMABLE, defaults)[2:] == []


def test_the_cosine_schedule_starts_at_the_rate_halves_midway_and_ends_at_zero():
    rates = [cosine_learning_rate(2e-5, it, 8) for it in range(9)]
    assert rates[0] == 2e-5 and rates[4] == pytest.approx(1e-5) and rates[8] == pytest.approx(0.0, abs=1e-20)
    assert all(a > b for a, b in zip(rates, rates[1:]))  # strictly decreasing
    assert rates[2] == pytest.approx(2e-5 * (1 + 2 ** -0.5) / 2)  # cos(pi / 4)
    with pytest.raises(ValueError, match="iterations must be > 0"):
        cosine_learning_rate(1e-4, 0, 0)
