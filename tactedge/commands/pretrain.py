"""``tactedge pretrain --method ae|mae|jepa --data PATH --out ENC_DIR``: encoder pretraining."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from tactedge._cli_types import COUNT, SEED, THREADS, InputPath, Number, OutputDir
from tactedge.commands._runs import end_of_run, main_rank
from tactedge.train.masks import MaskSettings  # torch-free, like the parser
from tactedge.train.profiles import get_pretrain_profile

_LR = Number(lo=0, lo_open=True, hi=100)
_SHARE = Number(lo=0, hi=1)  # the open ends are MaskSettings's rule, said there
_BATCH = Number(lo=1, hi=2**24, integer=True)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--method", required=True, choices=["ae", "mae", "jepa"],
                        help="autoencoder, masked autoencoder or CNN-JEPA")
    parser.add_argument("--data", required=True, metavar="PATH", type=InputPath(dirs=True),
                        help="dataset file, or a sharded corpus folder (--unlabelled)")
    parser.add_argument("--out", required=True, metavar="ENC_DIR", type=OutputDir(),
                        help="encoder directory")
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--split", choices=["50/50", "80/20", "95/5"],
                       help="pretrain on this split's pretraining part (fine-tune with the same "
                            "--split and --seed)")
    which.add_argument("--unlabelled", action="store_true",
                       help="pretrain on every sample of PATH (an unlabelled corpus)")
    parser.add_argument("--profile", default="cpu", choices=["smoke", "cpu", "paper"],
                        help="smoke: seconds; cpu: a 2-core workstation; paper: 150 epochs")
    parser.add_argument("--seed", type=SEED, default=0, help="seeds split, init, order, masks")
    parser.add_argument("--latent", default="prepool", choices=["prepool", "reshape"],
                        help="time-preserving map before the last pool, or the study's "
                             "channel-to-time reshape")
    parser.add_argument("--reshape-positions", type=COUNT, default=16,
                        help="time positions the reshape latent folds channels into")
    parser.add_argument("--mask-ratio", type=_SHARE,
                        help="share of time the MAE hides (default 0.75; Table I: 0.7)")
    parser.add_argument("--context-ratio", type=_SHARE,
                        help="share of time JEPA's context hides (default 0.6, Table I)")
    parser.add_argument("--mask-blocks", type=COUNT, help="blocks per mask (default 3)")
    parser.add_argument("--targets", type=COUNT, help="JEPA target blocks (default 4)")
    parser.add_argument("--target-scale", type=_SHARE, nargs=2, metavar=("LO", "HI"),
                        help="share of the encoded sequence per target block (0.15 0.2)")
    parser.add_argument("--jepa-loss", default="l2", choices=["l2", "smooth_l1"],
                        help="l2 (the study) or smooth_l1 (CNN-JEPA's code)")
    parser.add_argument("--jepa-keep", default="target", choices=["target", "context"],
                        help="which JEPA encoder to keep (default: the EMA target)")
    parser.add_argument("--device", default="auto", help="auto | cpu | cuda | cuda:N")
    parser.add_argument("--precision", default="fp32", choices=["auto", "fp32", "bf16"])
    parser.add_argument("--threads", type=THREADS, help="torch CPU threads (default: torch's)")
    parser.add_argument("--epochs", type=COUNT, help="override the profile's epoch count")
    parser.add_argument("--batch-size", type=_BATCH, help="override the profile's batch size")
    parser.add_argument("--lr", type=_LR, help="override the profile's learning rate")
    parser.add_argument("--shard-groups", type=COUNT, metavar="N",
                        help="a sharded corpus (a folder with corpus.json): split its shards "
                             "into N groups, one per rank (default: the number of ranks); one "
                             "process with --shard-groups N trains what N ranks train")
    parser.add_argument("--force", action="store_true", help="overwrite an existing encoder")
    parser.add_argument("--resume", action="store_true",
                        help="keep an epoch checkpoint in OUT/resume.pt and go on from one "
                             "left there by a killed run of the same command")
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")


def _settings(args: argparse.Namespace) -> Any:
    changes: dict[str, Any] = {}
    for name, value in (("mae_ratio", args.mask_ratio), ("context_ratio", args.context_ratio),
                        ("blocks", args.mask_blocks), ("targets", args.targets)):
        if value is not None:
            changes[name] = value
    if args.target_scale is not None:
        changes["target_scale"] = tuple(args.target_scale)
    return MaskSettings(**changes)


def run(args: argparse.Namespace) -> int:
    # torch: imported when the command runs, so its --help and refusals work without it
    from tactedge.train.pretrain import PretrainRequest, pretrain
    from tactedge.train.resume import CHECKPOINT_NAME, checkpoint_for

    profile = get_pretrain_profile(args.profile)
    changes = {k: v for k, v in (("epochs", args.epochs), ("batch_size", args.batch_size),
                                 ("lr", args.lr)) if v is not None}
    if changes:
        profile = profile.with_(**changes)
    req = PretrainRequest(
        data=Path(args.data), out=Path(args.out), method=args.method, profile=profile,
        split=args.split, unlabelled=args.unlabelled, seed=args.seed, latent=args.latent,
        reshape_positions=args.reshape_positions, masks=_settings(args),
        jepa_loss=args.jepa_loss, jepa_keep=args.jepa_keep, device=args.device,
        precision=args.precision, threads=args.threads, force=args.force,
        progress=not args.quiet,
        resume=checkpoint_for(Path(args.out), args.resume), shard_groups=args.shard_groups,
    )
    config = pretrain(req)
    end_of_run(config, req.resume, args.out, "encoder", Path(args.out) / CHECKPOINT_NAME)
    if not main_rank():
        return 0  # torchrun: rank 0 prints the summary once
    m, t = config["metrics"], config["timing"]
    summary = {
        "enc_dir": args.out, "method": config["method"], "latent": config["pretrain"]["latent"],
        "profile": config["profile"]["name"], "seed": config["seed"],
        "split": (config["split"] or {}).get("name"), "samples": config["data"]["used"],
        "final_loss": m["final_loss"], "target_std": m["target_std"],
        "epochs_run": m["epochs_run"], "fit_seconds": t["fit_seconds"],
        "seconds_per_epoch": t["seconds_per_epoch"], "device": t["device"],
    }
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(
            f"{summary['method']} ({summary['latent']} latent, {summary['profile']} profile, "
            f"seed {summary['seed']}) on {summary['samples']} samples: loss "
            f"{summary['final_loss']:.4f} after {summary['epochs_run']} epochs, "
            f"{summary['fit_seconds']:.1f} s on {summary['device']} -> {args.out}"
        )
    sys.stdout.flush()
    return 0
