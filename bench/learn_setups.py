"""What bench/learn_bench.py trains and scores: the variants of the cpu recipe (overrides of
its config fields), the real sources and the setups (training frames and the kinds of test
views, never mixed)."""

from __future__ import annotations

from p2net.model.pyramid import OFFICIAL_NEIGHBOR_LIMITS, SLIM_NEIGHBOR_LIMITS

#: The official values of the choices the cpu preset makes otherwise (p2net.train.config).
OFFICIAL: dict = {
    "loss.desc_divide_by_zeta": True, "loss.masked_negatives": "official",
    "loss.det_hardest": "mean", "det_warmup_epochs": 1.0, "data.image_norm": "per-image",
    "data.jitter_kind": "uniform", "model.norm": "none", "model.pixel_bias": "official",
    "model.point_layout": "official", "model.neighbor_limits": OFFICIAL_NEIGHBOR_LIMITS}
#: The pieces of OFFICIAL a leave-one-out run gives back to the cpu preset's values.
LEAVE_OUT: dict[str, dict] = {
    "loss": {"loss.desc_divide_by_zeta": False, "loss.masked_negatives": "dropped",
             "loss.det_hardest": "max"},
    "warmup": {"det_warmup_epochs": 0.0},
    "perimage": {"data.image_norm": "imagenet"},
    "uniform": {"data.jitter_kind": "gaussian"},
    "nonorm": {"model.norm": "instance"},
    "network": {"model.pixel_bias": "all", "model.point_layout": "slim",
                "model.neighbor_limits": SLIM_NEIGHBOR_LIMITS},
}

VARIANTS: dict[str, dict] = {
    # the cpu preset: quarter-resolution images, a 2.5 cm pyramid (the best 20-minute
    # recipe measured on (b) and (c))
    "cpu": {},
    # the cpu preset before issue 51 (x0.1 per 2000 steps): what i51-cpu-s* and every
    # result before them trained with (their commits' `cpu` variant)
    "cpu-decay2000": {"lr_decay_steps": 2000},
    # the earlier cpu preset for 60 minutes (6600 steps): its 2000-step decay stretched by
    # the same 3x, so the learning rate ended where the 20-minute recipe's did
    "cpu-60": {"lr_decay_steps": 6000},
    # Issue 51's long curve: the earlier cpu preset for 8x its steps (40,000), its decay
    # stretched by the same 8x (x0.1 per 16,000 steps: at 2000 the rate is 1e-8 by step
    # 10,000 and nothing moves). Run for 5000 steps on 3 seeds it beat the 2000-step decay
    # on every seed and became `cpu`'s decay (docs/benchmarks.md); the name stays for the
    # results that carry it.
    "cpu-x8": {"lr_decay_steps": 16000},
    # the cpu preset before it: half-resolution images on 1.5 cm shards
    "half": {"data.resize": 0.5, "model.first_voxel_m": 0.015},
    "batch": {"model.norm": "batch"},
    "halving": {"model.decoder": "halving"},
    "group": {"model.norm": "group"},
    "uniform": {"data.spacing": 0.0},
    "crop": {"data.resize": 1.0, "data.crop_px": 128, "data.crop_points": True,
             "data.spacing": 0.0, "model.first_voxel_m": 0.015},
    "quarter": {"data.resize": 0.25, "model.first_voxel_m": 0.025},
    "quarter-photo": {"data.photometric": 0.3},
    "quarter-fullneg": {"loss.det_negatives": "full"},
    "quarter-lr3e-4": {"lr": 3e-4},
    # the cpu preset with the points' colours as input of the point branch (the paper feeds
    # geometry alone): pixel and point then share what they look like
    "cpu-rgb": {"data.point_features": "ones+rgb"},
    "cpu-rgb-photo": {"data.point_features": "ones+rgb", "data.photometric": 0.3},
    "cpu-fullneg": {"loss.det_negatives": "full"},
    "quarter-wide": {"model.point_width": 64,
                     "model.pixel_channels": (32, 32, 64, 64, 128, 128, 128, 128, 128)},
    # Issue 36: one departure from the official code at a time, from the cpu preset
    # (docs/p2net.md, "Where this differs from the official code").
    "cpu-zeta": {"loss.desc_divide_by_zeta": True},  # 3: circle loss / zeta
    "cpu-warmup": {"det_warmup_epochs": 1.0},  # 4: descriptors alone for the first epoch
    "cpu-perimage": {"data.image_norm": "per-image"},  # 5: each image's own mean and std
    "cpu-uniform": {"data.jitter_kind": "uniform"},  # 6: U[0, 5 mm) jitter
    "cpu-radius3": {"loss.safe_radius_scale": 3.0},  # 7: R_P 4.5 cm, R_I 9 px
    # 8: dilations scaled with the image (receptive field 27 px = 17 % of 160 px) ...
    "cpu-dil": {"model.pixel_dilations": (1, 1, 1, 1, 1, 1, 1, 2, 4)},
    # ... and image-scale augmentation over the 2x between TUM's and 7-Scenes' depths
    "cpu-scale": {"data.scale_jitter": 0.4},
    "cpu-nonorm": {"model.norm": "none"},  # 9: biases only in the point branch
    # Issue 43: the cpu widths and resolution with every official choice (the official
    # loss, its masked negatives and detector term, one epoch of descriptors then both,
    # per-image colour, uniform jitter, biases only in the point branch, the official pixel
    # biases, point blocks and neighbour caps; evaluation detects as the official code by
    # default), at the cpu preset's learning rate and decay (x0.1 per 2000 steps for the
    # committed i51-cpu-official-s* and pieces runs, 16,000 since) ...
    "cpu-official": OFFICIAL,
    # ... and each official piece left out in turn (its cpu value back)
    **{f"cpu-official-no-{name}": {**OFFICIAL, **back} for name, back in LEAVE_OUT.items()},
}
METRICS = ("inlier_ratio", "feature_matching_recall", "keypoint_repeatability", "recall",
           "registration_recall")
TUM = "rgbd_dataset_freiburg1_xyz"

#: source -> (dataset, root under DATA, scene)
SOURCES = {"tum": ("tum", "tum", TUM), "redkitchen": ("7scenes", "7scenes", "redkitchen"),
           "stairs": ("7scenes", "7scenes", "stairs"),
           # issue 51's second and third rooms: the whole fr1_rpy sequence (the same desk
           # as fr1_xyz, turned about three axes) and 100 frames of a SUN3D scene
           "rpy": ("tum", "tum", "rgbd_dataset_freiburg1_rpy"),
           "sun3d": ("folder", "sun3d", "sun3d-sample")}
#: (source, first frame, last frame + 1)
Range = tuple[str, int, int]
#: The kinds of test views the synthetic mixes share.
FAR_TUM = {"name": "far (TUM 650-797)", "pairs": [("tum", 650, 800)], "map": [("tum", 0, 500)]}
SEVEN_SCENES = {"name": "other source (7-Scenes)",
                "pairs": [("redkitchen", 0, 100), ("stairs", 0, 100)],
                "queries": [("redkitchen", 40, 100)], "map": [("redkitchen", 0, 40)]}
SETUPS: dict[str, dict] = {
    "tum": {
        "train": [("tum", 0, 500)],
        "views": {
            "a": {"name": "adjacent (TUM 500-529)", "pairs": [("tum", 500, 530)],
                  "map": [("tum", 0, 500)]},
            "b": {"name": "far (TUM 650-797)", "pairs": [("tum", 650, 800)],
                  "map": [("tum", 0, 500)]},
            # for choosing evaluation-time settings (issue 51's keypoint spread): frames
            # neither trained on nor scored as (b), 30 to 150 frames after training
            "v": {"name": "validation (TUM 530-649)", "pairs": [("tum", 530, 650)]},
            "c": {"name": "other source (7-Scenes)",
                  "pairs": [("redkitchen", 0, 100), ("stairs", 0, 100)],
                  "queries": [("redkitchen", 40, 100)], "map": [("redkitchen", 0, 40)]},
        },
    },
    # Synthetic rooms (p2data synth --variety, folder layout: every scene its own room,
    # textures, lights and sensor), alone and with real sources. (c) is a source the run
    # never saw a frame of; with 7-Scenes in training there is none left here, so that mix
    # reports (d), another scene of a source it saw, instead.
    "syn": {"train": [("synthetic", 0, 10**9)], "weights": {"synthetic": 1.0},
            "views": {"b": FAR_TUM, "c": SEVEN_SCENES}},
    "syn+tum": {"train": [("synthetic", 0, 10**9), ("tum", 0, 500)],
                "weights": {"synthetic": 1.0, "tum": 1.0},
                "views": {"b": FAR_TUM, "c": SEVEN_SCENES}},
    "syn+tum+7s": {
        "train": [("synthetic", 0, 10**9), ("tum", 0, 500), ("redkitchen", 0, 40)],
        "weights": {"synthetic": 1.0, "tum": 1.0, "7scenes": 1.0},
        "views": {
            "b": FAR_TUM,
            # stairs' 9 public frames are its queries: no map left to localise against
            "d": {"name": "another scene of a seen source (7-Scenes stairs)",
                  "pairs": [("stairs", 0, 100)]},
        },
    },
    # More than one room (issue 51): TUM fr1_xyz 0-499 as in ``tum``, the whole fr1_rpy
    # sequence and the SUN3D sample, a third of the steps from SUN3D (weights by source:
    # tum 2, folder 1). (c) is still a source none of them is; (b) is no longer far from
    # every training view (fr1_rpy films the same desk), so read (c).
    "rooms": {"train": [("tum", 0, 500), ("rpy", 0, 10**9), ("sun3d", 0, 10**9)],
              "weights": {"tum": 2.0, "folder": 1.0},
              "views": {"b": FAR_TUM, "c": SEVEN_SCENES}},
    "7scenes": {
        "train": [("redkitchen", 0, 40)],
        "views": {
            "a": {"name": "adjacent (redkitchen 40-57)", "pairs": [("redkitchen", 40, 100)],
                  "map": [("redkitchen", 0, 40)]},
            "c": {"name": "other source (TUM 650-797)", "pairs": [("tum", 650, 800)],
                  "map": [("tum", 500, 650)]},
        },
    },
}
