"""After Algorithm 1: the before/after tables, the validation curve and the disparity strip."""
from __future__ import annotations

import os


from zole.checkpoint import load_checkpoint
from zole.data.factory import make_dataset, make_ground_truth
from zole.evaluation import evaluate, model_predictor
from zole.inference import predict

from .report import markdown_table, plot_validation_curve, save_comparison_strip, write_json
from .zole_train import ZoleRun, train_zole


def test_sets(run: ZoleRun):
    """(name, dataset, ground truth, metrics) of the target and synthetic test splits."""
    sets = []
    target = make_dataset(run.val, "test", run.val_root, run.num_val, run.image_size, run.seed,
                          hide_ground_truth=True)
    gt = make_ground_truth(run.val, make_dataset(run.val, "test", run.val_root, run.num_val,
                                                 run.image_size, run.seed), "test", run.num_val,
                           run.image_size, run.seed)
    sets.append((f"target test ({run.val})", target, gt, ("psnr", "ssim", "epe", "3px")))
    synthetic = make_dataset(run.synthetic, "test", run.synthetic_root, run.num_val, run.image_size, run.seed)
    sets.append((f"synthetic test ({run.synthetic})", synthetic, None, ("epe", "3px")))
    return sets


def finish_run(run: ZoleRun, argv, report: bool = True) -> int:
    model, result = train_zole(run, argv=argv)
    if int(os.environ.get("RANK", "0")) != 0:  # rank 0 validates, writes and reports
        return 0
    if result.stopped_early:
        print(f"stopped at iteration {result.iteration}: {run.out}/last.pt saved; continue with --resume")
        return 130
    print(f"finished {result.iteration} iterations; best validation PSNR {result.best_metric:.3f} dB "
          f"-> {run.out}/best.pt")
    if result.history:
        plot_validation_curve(result.history, os.path.join(run.out, "validation_psnr.png"),
                              title=f"{run.zole.mode}: validation PSNR (cf. the paper's Fig. 5)")
    if not report:
        return 0
    before = load_checkpoint(run.checkpoint)
    after = load_checkpoint(os.path.join(run.out, "best.pt"))
    tables, results = [], {}
    for name, dataset, gt, columns in test_sets(run):
        rows = {}
        for label, net in (("before (pretrained)", before), (f"after ({run.zole.mode}, best.pt)", after)):
            rows[label] = evaluate(model_predictor(net), dataset, gt, progress=False)
        results[name] = rows
        tables.append(f"### {name}, {len(dataset)} pairs\n\n" + markdown_table(rows, columns))
    text = "\n\n".join(tables)
    print("\n" + text + "\n")
    with open(os.path.join(run.out, "results.md"), "w") as fh:
        fh.write(text + "\n")
    write_json(os.path.join(run.out, "results.json"), results)
    # left / before / after for a few validation pairs
    val = make_dataset(run.val, "val", run.val_root, run.num_val, run.image_size, run.seed,
                       hide_ground_truth=True)
    picks = list(range(min(3, len(val))))
    samples = [val[i] for i in picks]
    save_comparison_strip([s["left"] for s in samples],
                          {"before": [predict(before, s["left"], s["right"]) for s in samples],
                           "after": [predict(after, s["left"], s["right"]) for s in samples]},
                          os.path.join(run.out, "comparison.png"))
    return 0


__all__ = ["finish_run", "test_sets"]
