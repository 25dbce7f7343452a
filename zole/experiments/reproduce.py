"""The paper's experiments on our embedded domains: Table 1, Table 3, Fig. 3 and Fig. 5.

``reproduce(config)`` runs, into ``config.out``:

1. five adaptations of the pretrained model with ``zole.training.zole_train`` on one code
   path: DispNetC-80, ZOLE-S, ZOLE, ZOLE with ``make demo``'s changes (``VARIANTS``: not
   in the paper) and the Tonioni et al. (ICCV 2017)-style baseline
   (``zole.training.proxy``), each in ``OUT/runs/MODE`` (a finished run is reused, an
   interrupted one resumed, so a rerun after Ctrl-C continues);
2. Table 1: every model, plus OpenCV's StereoSGBM and AD-Census, on the target (phone) test
   split (PSNR and SSIM of the synthesised left image as in the paper, and EPE / 3-px error
   from the hidden ground truth, which the paper did not have) and the synthetic-80 test split
   (EPE, 3-px error). The adapted models enter with ``adapted.pt``: ``best.pt`` (the paper
   keeps the best model by validation PSNR), blended with the start where the row's
   ``--blend`` is below 1 (the demo's row), and, in a second table, with ``last.pt``;
3. Table 3: the pretrained model's 3-px error on the target test split at several input
   resolutions, and Fig. 3, its disparity of one pair at r = 1, 1.5, 2;
4. ``results.md`` with the tables, the paper's claims checked against the numbers, the
   figures (``validation_psnr.png``: Fig. 5; ``comparison.png``; ``scale_diversity.png``) and
   the time of every stage; ``results.json`` with every number;
5. the same tables into a results document (``--results-doc``, see ``results_document``): the
   section between ``<!-- reproduce:PRESET:begin -->`` and ``<!-- reproduce:PRESET:end -->`` is
   replaced, the rest of the document kept, the markers appended when absent. By default
   (``auto``) that is this checkout's ``docs/RESULTS.md``, and only for a run of the preset as
   it is: a run with another model, fewer modes or matchers, other sizes or another seed is an
   experiment, and writes only where ``--results-doc PATH`` says.

Presets: ``cpu`` is ``tools/train_zole.py --preset cpu`` for every mode (320 x 320 pairs,
360 iterations, tested fed at 427 x 427: the paper's 1024 / 768) and finishes within an hour
on a 2-core machine; ``paper`` uses the paper's
sizes (768 x 768 phone pairs, 1900 / 320 / 320, 8000 synthetic pairs, 10^4 iterations, tests
at 1024 x 1024), for a GPU.
"""
from __future__ import annotations

import dataclasses
import json
import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

from zole.baselines import baseline_predictor
from zole.checkpoint import DEFAULT_CHECKPOINT, load_checkpoint, read_checkpoint
from zole.cli import UserError, to_jsonable, with_leaves, write_resolved_config
from zole.config import ComputeOptions
from zole.data import InMemoryCache, collate_stereo
from zole.data.factory import evaluation_data, make_dataset
from zole.devices import resolve_device
from zole.evaluation import evaluate, model_predictor
from zole.report import (check_section, markdown_table, plot_validation_curves, replace_section,
                         save_comparison_strip, write_json)
from zole.experiments.scale_diversity import (format_resolution, jsonable_metrics,
                                  save_zoom_strip, scale_diversity, scales_of)
from zole.experiments.zole_report import TRUTH, ground_truth_photometric
from zole.training.engine import recipe_differences
from zole.training.presets import DEMO_CHANGES, DEMO_ITERATIONS
from zole.training.zole_train import (ADAPTED, ZoleRun, cpu_preset, num_test_pairs, train_zole,
                                      write_adapted)

# Table 1's adapted models, in the paper's order, and their display names.
ADAPTATIONS = {"dispnetc-80": "DispNetC-80", "zole-s": "ZOLE-S", "zole": "ZOLE",
               "zole-demo": "ZOLE with make demo's changes",
               "tonioni": "Tonioni et al.-style (AD-Census, LR check)"}
PRETRAINED = "DispNetC (pretrained)"
SHORT = {"dispnetc-80": "DispNetC-80", "zole-s": "ZOLE-S", "zole": "ZOLE", "zole-demo": "ZOLE (demo)",
         "tonioni": "Tonioni-style"}
# Rows that are not a mode of Algorithm 1 as published: {row: (the zole_train mode, its leaves)}.
VARIANTS = {"zole-demo": ("zole", DEMO_CHANGES)}
CLASSICAL = {"sgbm": "StereoSGBM (OpenCV)", "ad-census": "AD-Census"}
TARGET_COLUMNS = ("psnr", "ssim", "epe", "3px")
SYNTHETIC_COLUMNS = ("epe", "3px")
# The document that --results-doc auto writes: the repository's (absent from an installed package).
RESULTS_DOC = Path(__file__).resolve().parents[2] / "docs" / "RESULTS.md"
# The settings that make a run the documented one: --results-doc auto writes only when every one
# of them is the default (out, device, threads and progress do not change what is measured).
DOCUMENTED_SETTINGS = ("checkpoint", "modes", "classical", "iterations", "num_test", "resolutions",
                       "seed")


@dataclass
class ReproduceConfig(ComputeOptions):
    """Settings of ``tools/reproduce.py`` (flags are derived from these fields)."""

    preset: str = field(default="cpu", metadata={"help": "cpu: within an hour on 2 cores; paper: the paper's sizes (GPU)", "choices": ("cpu", "paper")})
    out: str = field(default="runs/reproduce", metadata={"help": "output folder (results.md, results.json, figures, runs/)"})
    checkpoint: Optional[str] = field(default=None, metadata={"help": f"pretrained model (default: the shipped {DEFAULT_CHECKPOINT.name})"})
    modes: Tuple[str, ...] = field(default=tuple(ADAPTATIONS), metadata={"help": "adaptations to train and compare", "choices": tuple(ADAPTATIONS)})
    classical: Tuple[str, ...] = field(default=tuple(CLASSICAL), metadata={"help": "classical matchers in Table 1", "choices": tuple(CLASSICAL)})
    iterations: Optional[int] = field(default=None, metadata={"help": "iterations of every adaptation (default: the preset's)"})
    num_test: Optional[int] = field(default=None, metadata={"help": "test pairs per split (default: the preset's)"})
    resolutions: Tuple[str, ...] = field(default=(), metadata={"help": "Table 3 input resolutions (default: the preset's)"})
    seed: int = field(default=0, metadata={"help": "seed of the data and of every run"})
    # ComputeOptions' --threads, where 0 means the preset's value (the cpu preset's is 1)
    threads: int = field(default=0, metadata={"help": "torch CPU threads (0: the preset's)"})
    progress: bool = field(default=True, metadata={"help": "show progress bars"})
    results_doc: str = field(default="auto", metadata={"help": "markdown document whose section <!-- reproduce:PRESET:begin/end --> gets the tables: auto (this checkout's docs/RESULTS.md, for a run of the preset as it is), none, or a path"})


@dataclass
class _Preset:
    run: ZoleRun                       # the training run every mode starts from
    num_test: int                      # pairs of each test split
    test_resolution: Optional[Tuple[int, int]]  # network input size at test time (None: native)
    resolutions: Tuple[str, ...]       # Table 3
    max_disparity: int                 # classical matchers' search range


def preset(config: ReproduceConfig) -> _Preset:
    """The sizes of ``config.preset``, then the overrides of ``config``."""
    if config.preset == "cpu":
        run = cpu_preset(ZoleRun())
        # the paper's test resolution relative to the training pairs (1024 / 768): 320 -> 427
        fed = tuple(round(run.zole.test_scale * size) for size in run.image_size)
        chosen = _Preset(run, num_test=num_test_pairs(run), test_resolution=fed,
                         resolutions=("192", "256", "320", "384", "448", "512", "640"),
                         max_disparity=run.proxy_max_disparity)
    elif config.preset == "paper":
        run = dataclasses.replace(ZoleRun(), num_target=1900, num_synthetic=8000, num_val=320)
        chosen = _Preset(run, num_test=320, test_resolution=(1024, 1024),
                         resolutions=("512", "768", "1024", "1280", "1536"),
                         max_disparity=run.proxy_max_disparity)
    else:
        raise ValueError(f"--preset must be cpu or paper, got {config.preset!r}")
    run = dataclasses.replace(chosen.run, checkpoint=config.checkpoint, seed=config.seed,
                              device=config.device, preset=config.preset)
    if config.threads:
        run = dataclasses.replace(run, threads=config.threads)
    if config.iterations is not None:
        if config.iterations < 1:
            raise ValueError(f"--iterations must be >= 1, got {config.iterations}")
        val_every = min(run.zole.val_every, config.iterations)
        run = dataclasses.replace(run, zole=dataclasses.replace(
            run.zole, iterations=config.iterations, val_every=val_every))
    chosen.run = run
    if config.num_test is not None:
        chosen.num_test = config.num_test
    if config.resolutions:
        chosen.resolutions = tuple(config.resolutions)
    return chosen


def _mode_run(base: ZoleRun, mode: str, out: str) -> ZoleRun:
    """The run of row ``mode`` (an Algorithm 1 mode, or a ``VARIANTS`` row) in OUT/runs/MODE."""
    trained, leaves = VARIANTS.get(mode, (mode, {}))
    run = with_leaves(base, leaves) if leaves else base
    return dataclasses.replace(run, zole=dataclasses.replace(run.zole, mode=trained),
                               out=os.path.join(out, "runs", mode))


def results_document(config: ReproduceConfig) -> Tuple[Optional[Path], str]:
    """The document ``config.results_doc`` names and, when that is none, why. ``auto`` is
    ``RESULTS_DOC`` when it exists and every ``DOCUMENTED_SETTINGS`` is the default."""
    if config.results_doc == "none":
        return None, "--results-doc none"
    if config.results_doc != "auto":
        return Path(config.results_doc), ""
    defaults = ReproduceConfig()
    changed = [name for name in DOCUMENTED_SETTINGS if getattr(config, name) != getattr(defaults, name)]
    if changed:
        flags = ", ".join("--" + name.replace("_", "-") for name in changed)
        return None, f"{flags} differ from the preset's (--results-doc PATH writes anyway)"
    if not RESULTS_DOC.is_file():
        return None, f"{RESULTS_DOC} does not exist (not a checkout of the repository)"
    return RESULTS_DOC, ""


def section_name(config: ReproduceConfig) -> str:
    """The marked section of the results document that a run of ``config.preset`` replaces."""
    return f"reproduce:{config.preset}"


def document_section(results_md: str, out: str) -> str:
    """``results.md`` as a section of a larger document: every heading one level lower (its
    title becomes a ``##`` section), the figures named by their path in ``out``, and a line
    saying where it comes from."""
    figure = re.compile(r"`([\w.-]+\.png)`")
    lines = [figure.sub(lambda found: f"`{os.path.join(out, found.group(1))}`", line)
             for line in results_md.splitlines()]
    lines = ["#" + line if line.startswith("#") else line for line in lines]
    stamp = time.strftime("%Y-%m-%d", time.gmtime())
    lines.insert(1, f"\n*Written by `tools/reproduce.py` on {stamp} (UTC); its next run replaces "
                    f"this section.*")
    return "\n".join(lines)


class Interrupted(Exception):
    """A training run stopped by Ctrl-C (its last.pt is saved; rerunning continues it)."""


# What a finished or interrupted run in OUT/runs/MODE may differ in from the run asked for and
# still be reused: where it ran, and --blend, which mixes the finished run's best.pt with the
# start afterwards. A setting the run did not record (a field added since) counts as its
# default, what the run ran with (``recipe_differences``, as --resume does): a run from before
# a preset took up a new setting is trained again.
REUSABLE = ("resume", "overwrite", "out", "threads", "workers", "device", "blend")


def train_mode(run: ZoleRun, progress: bool = True) -> List[dict]:
    """Train one adaptation, or reuse / resume the one already in ``run.out``; returns its
    validation history."""
    last = os.path.join(run.out, "last.pt")
    if os.path.isfile(last):
        contents = read_checkpoint(last)
        recipe = (contents.get("metadata") or {}).get("recipe")
        if recipe is None or recipe_differences(recipe, to_jsonable(run), REUSABLE,
                                                defaults=to_jsonable(type(run)())):
            raise UserError(f"{run.out} holds a run with other settings; remove it or choose "
                            f"another --out")
        state = contents["training_state"]
        if int(state["iteration"]) >= run.zole.iterations:
            write_adapted(run)  # a finished run's model to hand on, also one older than adapted.pt
            return list(state["history"])
        run = dataclasses.replace(run, resume=True)
    else:
        # no last.pt: nothing to resume, so a folder a killed run left (logs only) starts afresh
        run = dataclasses.replace(run, overwrite=True)
    _, result = train_zole(run, argv=["zole.experiments.reproduce", run.zole.mode], progress=progress)
    if result.stopped_early:
        raise Interrupted(f"{run.zole.mode} stopped at iteration {result.iteration}; "
                                f"rerun the same command to continue")
    return list(result.history)


def _logged_seconds(folder: str) -> float:
    """Sum of the per-iteration seconds in a run's log.jsonl (0 when there is none)."""
    path = os.path.join(folder, "log.jsonl")
    if not os.path.isfile(path):
        return 0.0
    with open(path) as handle:
        return sum(float(json.loads(line).get("seconds", 0.0)) for line in handle if line.strip())


def _target_test(base: ZoleRun, num_test: int):
    return evaluation_data(base.val, "test", base.val_root, num_test, base.image_size, base.seed)


def _synthetic_test(base: ZoleRun, num_test: int):
    return make_dataset(base.synthetic, "test", base.synthetic_root, num_test, base.image_size,
                        base.seed)


def _start_is_best(history: Sequence[dict]) -> bool:
    """True when no validation after iteration 0 beat the start (best.pt = the pretrained model)."""
    best = [row for row in history if row.get("best")]
    return bool(best) and best[-1]["iteration"] == 0


def _claims(best: Dict[str, Dict[str, dict]], table3: Dict[str, dict],
            last: Optional[Dict[str, Dict[str, dict]]] = None,
            histories: Optional[Dict[str, Sequence[dict]]] = None,
            table3_synthetic: Optional[Dict[str, dict]] = None) -> List[str]:
    """The paper's three claims, each checked against our numbers."""
    lines = []
    target, synthetic = best["target"], best["synthetic"]
    last = last or {"target": {}, "synthetic": {}}
    histories = histories or {}

    def cell(rows, name, key):
        value = rows.get(name, {}).get(key)
        return "-" if value is None else (f"{100 * value:.2f}%" if key == "3px" else f"{value:.3f}")

    if all(name in target for name in ("ZOLE", "ZOLE-S", PRETRAINED)):
        by_psnr = all(target["ZOLE"]["psnr"] > target[other]["psnr"] for other in (PRETRAINED, "ZOLE-S"))
        by_3px = all(target["ZOLE"]["3px"] < target[other]["3px"] for other in (PRETRAINED, "ZOLE-S"))
        verdict = "reproduced" if by_psnr and by_3px else (
            "partly reproduced" if by_psnr or by_3px else "not reproduced")
        line = (f"- *ZOLE beats the pretrained model and ZOLE-S on the target domain*: **{verdict}**. "
                f"PSNR {cell(target, 'ZOLE', 'psnr')} vs {cell(target, PRETRAINED, 'psnr')} (pretrained) "
                f"and {cell(target, 'ZOLE-S', 'psnr')} (ZOLE-S); 3-px error {cell(target, 'ZOLE', '3px')} "
                f"vs {cell(target, PRETRAINED, '3px')} and {cell(target, 'ZOLE-S', '3px')}.")
        if _start_is_best(histories.get("zole", [])):
            final = "ZOLE (last.pt)"
            line += (f" No validation after iteration 0 beat the start, so ZOLE's best.pt is the "
                     f"pretrained model; its final weights score PSNR {cell(last['target'], final, 'psnr')}"
                     f" and 3-px error {cell(last['target'], final, '3px')}.")
        lines.append(line)
    demo = ADAPTATIONS["zole-demo"]
    if demo in target and PRETRAINED in target:
        others = [name for name in (PRETRAINED, "ZOLE-S", "ZOLE") if name in target]
        beaten = [name for name in others if target[demo]["3px"] < target[name]["3px"]
                  and target[demo]["psnr"] > target[name]["psnr"]]
        rest = [name for name in others if name not in beaten]
        lines.append(
            f"- Not a claim of the paper: *{demo}* has both the lower 3-px error and the higher "
            f"PSNR against {', '.join(beaten) if beaten else 'none of them'}"
            + (f"; not against {', '.join(rest)}" if rest else "") + ". 3-px error "
            + ", ".join(f"{cell(target, name, '3px')} ({name})" for name in [demo] + others)
            + "; PSNR " + ", ".join(f"{cell(target, name, 'psnr')}" for name in [demo] + others) + ".")
    networks = {name: row for rows in (synthetic, last["synthetic"]) for name, row in rows.items()
                if name not in CLASSICAL.values()}
    if any(name.startswith("DispNetC-80") for name in networks):
        winner = min(networks, key=lambda name: networks[name]["epe"])
        verdict = "reproduced" if winner.startswith("DispNetC-80") else "not reproduced"
        if winner == PRETRAINED:  # name the synthetic-only run it beat instead of itself
            rival = min((name for name in networks if name.startswith("DispNetC-80")),
                        key=lambda name: networks[name]["epe"])
            best = (f"best is the pretrained model itself ({cell(networks, winner, 'epe')}), "
                    f"{rival} {cell(networks, rival, 'epe')}")
        else:
            best = (f"best is {winner} ({cell(networks, winner, 'epe')}), pretrained "
                    f"{cell(networks, PRETRAINED, 'epe')}")
        lines.append(
            f"- *DispNetC-80 is best on synthetic data* (networks with best.pt or last.pt, "
            f"synthetic-80 test EPE): **{verdict}**; {best}.")
    if len(table3) >= 3:
        labels = list(table3)
        errors = [table3[label]["3px"] for label in labels]
        lowest = int(np.argmin(errors))
        verdict = "reproduced" if 0 < lowest < len(errors) - 1 else "not reproduced"
        line = (f"- *The 3-px error first improves, then worsens, as the input resolution grows* "
                f"(target test): **{verdict}**; "
                + ", ".join(f"{label}: {100 * e:.2f}%" for label, e in zip(labels, errors))
                + f" (lowest at {labels[lowest]}).")
        if table3_synthetic:
            errors = {label: row["3px"] for label, row in table3_synthetic.items()}
            lowest_synthetic = min(errors, key=errors.get)
            line += (f" On the synthetic-80 test split the lowest is at {lowest_synthetic} "
                     f"({100 * errors[lowest_synthetic]:.2f}%, against "
                     f"{100 * next(iter(errors.values())):.2f}% at {next(iter(errors))}).")
        lines.append(line)
    return lines


def reproduce(config: ReproduceConfig, argv: Optional[Sequence[str]] = None) -> dict:
    """Run everything and write ``config.out``; returns the numbers of ``results.json``."""
    chosen = preset(config)
    base = chosen.run
    document, skipped = results_document(config)
    if document is not None:  # refuse a document it cannot write now, not after the runs
        try:
            check_section(document, section_name(config))
        except (OSError, ValueError) as error:
            raise UserError(f"--results-doc: {error}") from None
    if base.threads:
        torch.set_num_threads(base.threads)
    os.makedirs(config.out, exist_ok=True)
    write_resolved_config(config.out, config, argv)
    timings: Dict[str, float] = {}

    histories = {}
    for mode in config.modes:
        start = time.perf_counter()
        run = _mode_run(base, mode, config.out)
        reused = os.path.isfile(os.path.join(run.out, "last.pt"))
        histories[mode] = train_mode(run, config.progress)
        if reused:
            timings[f"train {mode} (earlier run; its iterations, without validation)"] = _logged_seconds(run.out)
        else:
            timings[f"train {mode}"] = time.perf_counter() - start

    start = time.perf_counter()
    device = resolve_device(base.device)
    nets = {PRETRAINED: load_checkpoint(config.checkpoint, map_location=device)}
    finals = {}
    for mode in config.modes:
        folder = os.path.join(config.out, "runs", mode)
        nets[ADAPTATIONS[mode]] = load_checkpoint(os.path.join(folder, ADAPTED), map_location=device)
        finals[ADAPTATIONS[mode]] = load_checkpoint(os.path.join(folder, "last.pt"), map_location=device)
    predictors = {name: model_predictor(net, resolution=chosen.test_resolution) for name, net in nets.items()}
    final_predictors = {mode: model_predictor(finals[ADAPTATIONS[mode]], resolution=chosen.test_resolution)
                        for mode in config.modes}
    classical = {CLASSICAL[name]: baseline_predictor(name, max_disparity=chosen.max_disparity)
                 for name in config.classical}
    # Every model reads the same pairs: render them (and the hidden ground truth) once.
    target, target_gt = _target_test(base, chosen.num_test)
    target = InMemoryCache(target)
    target_gt = None if target_gt is None else [target_gt[i] for i in range(len(target))]
    synthetic = InMemoryCache(_synthetic_test(base, chosen.num_test))

    def table(models):
        rows = {"target": {}, "synthetic": {}}
        for name, predict in models.items():
            rows["target"][name] = evaluate(predict, target, target_gt, progress=False)
            rows["synthetic"][name] = evaluate(predict, synthetic, None, progress=False)
        return rows

    best = table({**predictors, **classical})
    if target_gt is not None:  # the PSNR that the true disparity itself gets (no EPE: it is 0)
        best["target"][TRUTH] = ground_truth_photometric(target, target_gt)
    last = table({f"{ADAPTATIONS[mode]} (last.pt)": predict for mode, predict in final_predictors.items()})
    timings["Table 1"] = time.perf_counter() - start

    start = time.perf_counter()
    pretrained = nets[PRETRAINED]
    scales = scales_of(chosen.resolutions)
    at_scale = lambda scale: model_predictor(pretrained, scale.zoom, scale.resolution)  # noqa: E731
    table3 = scale_diversity(at_scale, scales, target, target_gt)
    table3_synthetic = scale_diversity(at_scale, scales, synthetic)
    pick = 0
    save_zoom_strip(lambda zoom: model_predictor(pretrained, zoom, chosen.test_resolution),
                    target[pick], os.path.join(config.out, "scale_diversity.png"),
                    ground_truth=target_gt[pick] if target_gt is not None else None)
    timings["Table 3"] = time.perf_counter() - start

    # The figure shows the adaptations' final weights: their best.pt may be the start itself.
    shown = {"pretrained": predictors[PRETRAINED]}
    shown.update({f"{SHORT[mode]} (last.pt)": predict for mode, predict in final_predictors.items()})
    shown.update(classical)
    _figures(config.out, histories, shown, target, target_gt)
    results = {
        "preset": config.preset, "pairs": {"target test": len(target), "synthetic test": len(synthetic)},
        "test_resolution": None if chosen.test_resolution is None else format_resolution(chosen.test_resolution),
        "table1": {split: {name: jsonable_metrics(m) for name, m in rows.items()} for split, rows in best.items()},
        "table1_last": {split: {name: jsonable_metrics(m) for name, m in rows.items()} for split, rows in last.items()},
        "table3": {label: jsonable_metrics(m) for label, m in table3.items()},
        "table3_synthetic": {label: jsonable_metrics(m) for label, m in table3_synthetic.items()},
        "validation": histories, "seconds": timings,
    }
    write_json(os.path.join(config.out, "results.json"), results)
    text = _markdown(config, chosen, best, last, table3, table3_synthetic, histories, timings, argv,
                     len(target), len(synthetic))
    with open(os.path.join(config.out, "results.md"), "w") as handle:
        handle.write(text)
    print(text)
    if document is not None:
        replace_section(document, section_name(config), document_section(text, config.out))
        print(f"tables written into {document} (section {section_name(config)})")
    else:
        print(f"no results document written: {skipped}")
    return results


def _figures(out: str, histories: Dict[str, List[dict]], predictors: Dict[str, object], target,
             target_gt, pairs: int = 3) -> None:
    if histories:
        plot_validation_curves({ADAPTATIONS[mode]: rows for mode, rows in histories.items()},
                               os.path.join(out, "validation_psnr.png"),
                               title="validation PSNR on the target domain (cf. Fig. 5)")
    picks = list(range(min(pairs, len(target))))
    samples = [target[i] for i in picks]
    batch = collate_stereo(samples)
    columns = {name: [m[0].numpy() for m in predict(batch["left"], batch["right"])]
               for name, predict in predictors.items()}
    if target_gt is not None:
        columns["ground truth"] = [np.asarray(target_gt[i], dtype=np.float32) for i in picks]
    save_comparison_strip([s["left"] for s in samples], columns, os.path.join(out, "comparison.png"))


def _markdown(config, chosen, best, last, table3, table3_synthetic, histories, timings, argv,
              n_target, n_synthetic) -> str:
    base = chosen.run
    cfg = base.zole
    command = " ".join(argv) if argv else "python tools/reproduce.py"
    fed = ("native size" if chosen.test_resolution is None
           else f"{format_resolution(chosen.test_resolution)}")
    parts = [
        f"# Zoom and Learn reproduced on the embedded domains (`--preset {config.preset}`)\n",
        f"Command: `{command}`. Pretrained model: `{config.checkpoint or DEFAULT_CHECKPOINT.name}`. "
        f"Every adaptation: {cfg.iterations} iterations, batch {cfg.batch_size}, crops "
        f"{cfg.crop[0]}x{cfg.crop[1]} of {base.image_size[0]}x{base.image_size[1]} pairs, lr "
        f"{cfg.solver.lr:g}, zoom r = {cfg.zoom:g}, validation every {cfg.val_every} on "
        f"{base.num_val} target pairs by PSNR; {base.num_target} target and {base.num_synthetic} "
        f"synthetic training pairs; seed {base.seed}. Networks are tested at {fed}. The classical "
        f"matchers search {chosen.max_disparity} pixels.\n",
        "## Table 1: target and synthetic test splits\n",
        f"Adapted models with `adapted.pt`: `best.pt` (best validation PSNR, as in the paper), "
        f"blended with the start where the row's --blend is below 1. Target test: "
        f"{n_target} phone pairs; EPE and 3-px error use the hidden ground truth, which the paper "
        f"did not have."
        + (" The last row is the left view synthesised with the true disparity: the PSNR a model "
           "that matched exactly would get (the two cameras differ)." if TRUTH in best["target"] else "")
        + "\n",
        markdown_table(best["target"], TARGET_COLUMNS), "",
    ]
    if "zole-demo" in histories:
        parts += [f"{ADAPTATIONS['zole-demo']}: ZOLE with "
                  + ", ".join(f"`--{key.replace('_', '-')} {value:.4g}`" if isinstance(value, float)
                              else f"`--{key.replace('_', '-')} {value}`"
                              for key, value in DEMO_CHANGES.items())
                  + " (`tools/train_zole.py --preset demo`, what `make demo` runs, but for the "
                  f"length of the other rows: make demo runs {DEMO_ITERATIONS} iterations; not in "
                  "the paper).\n"]
    parts += [
        f"Synthetic-80 test: {n_synthetic} pairs.\n",
        markdown_table(best["synthetic"], SYNTHETIC_COLUMNS), "",
    ]
    if last["target"]:
        parts += ["The same adaptations with their final weights (`last.pt`), target test and "
                  "synthetic-80 test:\n",
                  markdown_table(last["target"], TARGET_COLUMNS), "",
                  markdown_table(last["synthetic"], SYNTHETIC_COLUMNS), ""]
    parts += ["## Table 3: scale diversity of the pretrained model\n",
              "Target test split (the paper's Table 3 uses KITTI, a target domain):\n",
              markdown_table(table3, ("3px", "epe", "psnr", "ssim"), first="input resolution"), "",
              "Synthetic-80 test split (the source domain), for comparison:\n",
              markdown_table(table3_synthetic, ("3px", "epe"), first="input resolution"), "",
              "## The paper's claims\n",
              "\n".join(_claims(best, table3, last, histories, table3_synthetic)), "",
              "## Figures\n",
              "- `validation_psnr.png`: validation PSNR over iterations for every adaptation (Fig. 5)",
              "- `comparison.png`: left image and disparities of three target test pairs (the "
              "adaptations with their final weights, `last.pt`)",
              "- `scale_diversity.png`: the pretrained model's disparity at r = 1, 1.5, 2 (Fig. 3)", "",
              "## Validation PSNR (dB) over iterations\n"]
    for mode, rows in histories.items():
        parts.append(f"- {ADAPTATIONS[mode]}: " + ", ".join(f"{r['iteration']}: {r['psnr']:.2f}" for r in rows))
    parts += ["", "## Time (seconds)\n",
              "\n".join(f"- {stage}: {seconds:.0f}" for stage, seconds in timings.items()), ""]
    return "\n".join(parts) + "\n"


__all__ = ["ADAPTATIONS", "CLASSICAL", "VARIANTS", "Interrupted", "ReproduceConfig", "document_section",
           "preset", "reproduce", "results_document", "section_name", "train_mode"]
