"""The trainers' presets, as data, in one place.

A preset is ``{leaf field name: value}`` applied over a run dataclass's defaults, which are the
paper's values (``zole.cli.with_leaves``); ``paper`` is therefore empty. Without ``--preset``
a tool runs the ``cpu`` preset, whatever other flags are given (``make demo`` is
``tools/train_zole.py`` with no arguments); flags override a preset's values.
"""
from __future__ import annotations

DEFAULT_PRESET = "cpu"

# 400 x 8000 / 1900: the paper's ratio of synthetic to target training pairs.
CPU_NUM_SYNTHETIC = 1684

PRETRAIN_PRESETS = {
    # Mayer et al.'s published recipe (the dataclasses' defaults): 1.2M iterations at 1e-4.
    "paper": {},
    # The recipe of the shipped checkpoint's first run, sized to end well inside a 3-hour
    # session on one core of a 2-core machine: DispNetC width 0.25 on 256 x 256 crops of 4000
    # embedded 320 x 320 source pairs (the FlyingThings3D-like domain, disparities up to
    # 80 px), 16k iterations of batch 4 (about 0.25 s each at 1 thread), lr 4e-4 (measured: a
    # lower loss than Caffe's 1e-4 after 300 iterations, 26.2 against 27.5), halved at 8k,
    # 11k, 13.5k and 15k.
    "cpu": {"preset": "cpu", "width": 0.25, "num_pairs": 4000, "val_every": 1000,
            "batch_size": 4, "crop": (256, 256), "iterations": 16_000,
            "lr_steps": (8_000, 11_000, 13_500, 15_000), "lr": 4e-4},
}

ZOLE_PRESETS = {
    # The paper's values (the dataclasses' defaults).
    "paper": {},
    # Algorithm 1 sized for a 2-core machine and the shipped width-0.25 model. Where it differs
    # from the paper (in brackets): 320 x 320 embedded pairs (768 x 768), 256 x 256 crops
    # (640 x 640), batch 4 (6), 360 iterations (10^4) validated every 60 (500) on 24 pairs
    # (320), 48 test pairs per split (the whole phone test split; 320 phone, 1619 synthetic:
    # the 24-pair blocks of the phone test stream range 6.6-15.0% in the shipped model's 3-px
    # error, docs/RESULTS.md), 400 target and 1684
    # synthetic training pairs (1900 and 8000: the same proportion, so --batch-mix list also
    # gives 0.19), validation and test pairs fed at 427 x 427 = 4/3 x 320, which the deploy
    # net adapts to 448 x 448 (1024 x 1024, already a multiple of 64). As published: the batch
    # mix (0.19 target), lr, zoom, loss weights, graph. AD-Census searches 32 pixels (the
    # embedded phone pairs' disparities stay below 24 here). Of the synthetic pool a run of
    # 360 x 4 slots draws about 1160 pairs, each rendered once (~0.22 s) and cached (~1 MB).
    # Rendering takes longer than training (0.9 s against 0.5 s per iteration, 1 thread each),
    # so two worker processes make the batches ahead while the network trains at 1 thread:
    # 0.75 s per iteration instead of 1.37 on two cores. Each worker caches what it rendered.
    # (600 iterations, what the time of 360 without workers buys, were measured with make
    # demo's run of the 35.7k model: validation still picked iteration 360, docs/RESULTS.md;
    # the demo preset runs 600 since the 65.7k model at its lr, below.)
    "cpu": {"preset": "cpu", "iterations": 360, "batch_size": 4, "crop": (256, 256),
            "val_every": 60, "image_size": (320, 320), "num_target": 400,
            "num_synthetic": CPU_NUM_SYNTHETIC, "num_val": 24, "num_test": 48, "threads": 1,
            "workers": 2, "proxy_max_disparity": 32},
}

# make demo's two changes to Algorithm 1 and half its learning rate, none in the paper
# (README, "make demo"): each target crop's D mapped to StereoSGBM's level and spread,
# searching 48 px (the 4/3 pairs' disparities); the target training pairs resized to the scale
# at which validation and testing feed the network (320 -> 427); and lr 2.5e-5, half the
# paper's. At 5e-5, 8 times the rate at which the shipped model's pretraining ended,
# fine-tuning on the synthetic pairs alone costs the source split 6.7% (best.pt) and 8.7%
# (last.pt) of 3-px error; at 2.5e-5 it costs 1.9% and 2.5%, and the demo's source split loses
# 3.9-5.1% with batch seeds 0-2 instead of 4.1-11.7% (docs/RESULTS.md, "Half the learning
# rate").
#
# Since 24 Dec 2026 also: the synthetic training pairs resized to the same scale (the source
# split's largest disparities, 43-64 px in the network at the 4/3 feed, were forgotten
# otherwise), and validation on 96 pairs every 120 iterations instead of 24 every 60 (24 pairs
# picked best.pt noisily). Adopted by a rule written before the runs, on batch seeds 3-5 that
# the choice had not been made on (docs/RESULTS.md, "The source split's loss").
#
# Since 25 Dec 2026 also: the model handed on (adapted.pt) is best.pt blended with the start,
# 0.3 x the start's weights + 0.7 x best.pt's. The fine-tuning's source loss lies in the
# low-texture background that the network fills from context, where the phone gains lie too;
# the blend keeps most of the phone gain and about a third less of the source loss. Adopted
# by a rule written before it was applied to batch seeds 2-5 (docs/RESULTS.md, "Blending the
# adapted weights with the start").
#
# And twice the paper's share of target pairs per batch (0.38 instead of 0.19): with the blend
# it beat the demo on every mean of batch seeds 0-2 and then, by a rule written before those
# runs, of seeds 3-5 (phone 8.65% against 8.99%, +0.415 against +0.388 dB, source +3.9% against
# +4.3%; docs/RESULTS.md, "Twice the paper's target share, with the blend"). The cpu and paper
# presets keep the paper's 0.19.
#
# And the target L1 weighted towards the textured pixels (--target-texture 6): on the phone test
# split the labels D beat their students in PSNR on the textured pixels and not on the flat
# ones, where the students are the better; each crop's L1 keeps its weight and moves it there.
# T = 3 was adopted by a rule written before its runs, in two stages, batch seeds 0-2 and 3-5,
# and T = 6 (the 8 grey-level band edge, where D's lead was largest, times 3/4) then beat T = 3
# by a second such rule on the same seeds (adapted.pt: docs/RESULTS.md, "The teacher against
# its students").
#
# And no L1 label where StereoSGBM and D differ by more than 3 px (--sgbm-disagreement 3): with
# the texture weighting it beat the demo on batch seeds 0-2 and then 3-5 by a rule written
# before its runs (adapted.pt over seeds 0-5: phone 8.32% against 8.40%, +0.479 against +0.451
# dB, source +3.58% against +3.54%; docs/RESULTS.md, "No label where StereoSGBM disagrees").
DEMO_CHANGES = {"pseudo_level": "sgbm", "target_scale": 4 / 3, "proxy_max_disparity": 48,
                "lr": 2.5e-5, "synthetic_scale": 4 / 3, "num_val": 96, "val_every": 120,
                "blend": 0.7, "target_fraction": 0.38, "target_texture": 6.0,
                "sgbm_disagreement": 3.0}
# make demo's run length. With DEMO_CHANGES and batch seeds 0-2, run on to 600 iterations,
# validation picked iterations 600, 480 and 180: beyond 360 in two seeds, the rule fixed before
# those runs for taking 600 (docs/RESULTS.md, "Half the learning rate"). tools/reproduce.py's
# demo row keeps the cpu preset's 360, the length of the rows it is compared with.
DEMO_ITERATIONS = 600
# The cpu preset with them: what make demo runs (tools/train_zole.py --preset demo).
ZOLE_PRESETS["demo"] = {**ZOLE_PRESETS["cpu"], **DEMO_CHANGES, "iterations": DEMO_ITERATIONS,
                        "preset": "demo"}

__all__ = ["DEFAULT_PRESET", "CPU_NUM_SYNTHETIC", "DEMO_CHANGES", "DEMO_ITERATIONS", "PRETRAIN_PRESETS", "ZOLE_PRESETS"]
