"""``tactedge train --data PATH --out RUN_DIR [--init ENC_DIR]``: TacNet-II (or linear) training."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from tactedge._cli_types import COUNT, SEED, THREADS, InputPath, Number, OutputDir
from tactedge.commands._runs import end_of_run, main_rank
from tactedge.train.profiles import get_profile  # torch-free, like the parser

_LR = Number(lo=0, lo_open=True, hi=100)
_BATCH = Number(lo=1, hi=2**24, integer=True)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, metavar="PATH", type=InputPath(),
                        help="dataset file")
    parser.add_argument("--out", required=True, metavar="RUN_DIR", type=OutputDir(),
                        help="run directory to write")
    parser.add_argument(
        "--split", default="full", choices=["50/50", "80/20", "95/5", "full"],
        help="pretrain/downstream split of the non-test samples (default: full)",
    )
    parser.add_argument(
        "--profile", default="cpu", choices=["smoke", "cpu", "paper"],
        help="training protocol (default: cpu; paper = the study's 400 epochs)",
    )
    parser.add_argument("--model", default="tacnet", choices=["tacnet", "linear"],
                        help="TacNet-II CNN or the linear baseline on normalized windows")
    parser.add_argument(
        "--hold-out", metavar="KEY",
        help="test and validate on whole held-out values of provenance KEY (day, session, or "
             "a key of your own files): the new-day accuracy a robot sees. Default: the study's "
             "split, whose test shares the training days (same-day accuracy)",
    )
    parser.add_argument(
        "--augment", metavar="SPEC", default="none",
        help="sensor augmentation of every training batch: 'day' (a recording day's scale: "
             "per-taxel offset and gain, force, speed, taxel dropout), 'none' (default), "
             "'day,-speed' (one ingredient off) or offset=5,gain=0.08,force=0.08,speed=0.05,"
             "dropout=0.01 (docs/training.md)",
    )
    parser.add_argument("--head", choices=["tacnet", "mlp3"], help="classifier head (TacNet only)")
    parser.add_argument("--head-rank", type=Number(lo=1, hi=4096, integer=True), default=None,
                        metavar="R", help="factor the head's first FC through R features (its "
                        "size grows with the taxel count: for large skins)")
    parser.add_argument("--dropout", type=Number(lo=0, hi=1, hi_open=True),
                        help="override the model's dropout")
    parser.add_argument("--seed", type=SEED, default=0, help="seeds split, init and order")
    parser.add_argument("--device", default="auto", help="auto | cpu | cuda | cuda:N")
    parser.add_argument("--precision", default="auto", choices=["auto", "fp32", "bf16"],
                        help="bf16 mixed precision where the hardware has it (auto)")
    parser.add_argument("--threads", type=THREADS, help="torch CPU threads (default: torch's)")
    parser.add_argument("--epochs", type=COUNT, help="override the profile's epoch count")
    parser.add_argument("--batch-size", type=_BATCH, help="override the profile's batch size")
    parser.add_argument("--lr", type=_LR, help="override the profile's peak learning rate")
    parser.add_argument(
        "--patience", type=_patience, metavar="N|none", default=argparse.SUPPRESS,
        help="epochs without a better validation accuracy before stopping; 'none' trains every "
             "epoch and keeps the best (advised with few labels: a tiny validation set stops "
             "fine-tuning early on noise)",
    )
    parser.add_argument(
        "--init", metavar="ENC_DIR", type=InputPath(dirs=True),
        help="fine-tune from a pretrained encoder (tactedge pretrain) with Table I's dropout and "
             "learning rates for its method",
    )
    parser.add_argument("--force", action="store_true", help="overwrite an existing run")
    parser.add_argument("--resume", action="store_true",
                        help="keep an epoch checkpoint in OUT/resume.pt and go on from one "
                             "left there by a killed run of the same command")
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr")
    parser.add_argument("--json", action="store_true", help="print the run summary as JSON")


def _patience(text: str) -> int | None:
    if text.lower() == "none":
        return None
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"patience must be an integer >= 1 or 'none', got "
                                         f"{text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"patience must be >= 1 or 'none', got {value}")
    return value


def _summary(config: dict[str, Any], out: str) -> dict[str, Any]:
    m, t = config["metrics"], config["timing"]
    return {
        "run_dir": out,
        "method": config["method"],
        "split": config["split"]["name"],
        "split_sizes": config["split"]["sizes"],
        "test_kind": config["split"].get("kind", "same-day"),
        "augment": config.get("augment"),
        "seed": config["seed"],
        "profile": config["profile"]["name"],
        "test_accuracy": m["test_accuracy"],
        "val_accuracy": m["val_accuracy"],
        "best_epoch": m["best_epoch"],
        "epochs_run": m["epochs_run"],
        "fit_seconds": t["fit_seconds"],
        "seconds_per_epoch": t["seconds_per_epoch"],
        "total_seconds": t["total_seconds"],
        "device": t["device"],
        "precision": t["precision"],
        "threads": t["threads"],
        "init": (config.get("init") or {}).get("encoder"),
        "pretrain_seconds": (config.get("init") or {}).get("pretrain_seconds"),
    }


def run(args: argparse.Namespace) -> int:
    # torch: imported when the command runs, so its --help and refusals work without it
    from tactedge.train.augment import Augmentation
    from tactedge.train.resume import CHECKPOINT_NAME, checkpoint_for
    from tactedge.train.supervised import TrainRequest, train_supervised

    profile = get_profile(args.profile)
    changes = {
        k: v
        for k, v in (("epochs", args.epochs), ("batch_size", args.batch_size), ("lr", args.lr))
        if v is not None
    }
    if "patience" in vars(args):  # absent unless given (None means: no early stopping)
        changes["patience"] = args.patience
    if changes:
        profile = profile.with_(**changes)
    model: dict[str, Any] = {}
    if args.head is not None:
        model["head"] = args.head
    if args.head_rank is not None:
        model["head_rank"] = args.head_rank
    if args.dropout is not None:
        model["dropout"] = args.dropout
    req = TrainRequest(
        data=Path(args.data), out=Path(args.out), profile=profile, split=args.split,
        seed=args.seed, device=args.device, arch=args.model, threads=args.threads,
        model=model, force=args.force, progress=not args.quiet, precision=args.precision,
        init=Path(args.init) if args.init else None,
        resume=checkpoint_for(Path(args.out), args.resume),
        augment=Augmentation.parse(args.augment), hold_out=args.hold_out,
    )
    config = train_supervised(req)
    end_of_run(config, req.resume, args.out, "run", Path(args.out) / CHECKPOINT_NAME)
    if not main_rank():
        return 0  # torchrun: rank 0 prints the summary once
    summary = _summary(config, args.out)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        sizes = summary["split_sizes"]
        kind = ("new-day (held-out " + str(config["split"].get("hold_out")) + "s)"
                if summary["test_kind"] == "new-day" else "same-day (test shares the "
                "training days; --hold-out day measures new days)")
        val = ("no validation set: the last epoch is kept" if summary["val_accuracy"] is None
               else f"val accuracy {summary['val_accuracy']:.1%}")
        print(
            f"{summary['method']} ({summary['profile']} profile, split {summary['split']}, "
            f"seed {summary['seed']}): {kind} test accuracy {summary['test_accuracy']:.1%} "
            f"on {sizes['test']} samples (train {sizes['train']}, val {sizes['val']}; {val})"
        )
        print(
            f"best epoch {summary['best_epoch']}/{summary['epochs_run']}, "
            f"{summary['fit_seconds']:.1f} s on {summary['device']} "
            f"({summary['seconds_per_epoch']:.2f} s/epoch) -> {args.out}"
        )
    sys.stdout.flush()
    return 0
