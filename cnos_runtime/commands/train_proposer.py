"""Train the class-agnostic `learned` proposer on datasets rendered by cnos-render-scene.

    cnos train-proposer DATA [DATA ...] --out RUN [--steps 3000] [--resume]
    cnos train-proposer DATA [DATA ...] --out RUN --objectness [--images N]

DATA: folders holding rendered datasets (searched for render_info.json; see scripts/proposer_data.py for the
procedural training scenes). RUN gets checkpoint.pt, log.jsonl, loss_curve.png and, at the end,
proposer_lite0.safetensors with proposer_lite0.json. Ctrl-C saves a checkpoint; --resume continues from it.
--objectness trains the proposals' objectness score instead, on the candidates the network (the shipped one,
or --weights) decodes from the training images: RUN gets proposer_objectness.safetensors and .json.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from ..train_proposer.config import TrainConfig

    defaults = TrainConfig()
    parser.add_argument("data", type=Path, nargs="+", help="folders with rendered datasets")
    parser.add_argument("--out", type=Path, required=True, help="run folder (checkpoint, curve, weights)")
    parser.add_argument("--steps", type=int, default=defaults.steps)
    parser.add_argument("--minutes", type=float, default=defaults.minutes,
                        help="wall-clock budget; the learning-rate schedule ends when it is spent (0: by steps)")
    parser.add_argument("--batch", type=int, default=defaults.batch)
    parser.add_argument("--lr", type=float, default=defaults.lr)
    parser.add_argument("--cache", type=int, default=defaults.cache, help="training samples kept as features")
    parser.add_argument("--warm-cache", type=int, default=defaults.warm_cache)
    parser.add_argument("--val-every", type=int, default=defaults.val_every,
                        help="every Nth dataset (sorted) is the validation split")
    parser.add_argument("--val-images", type=int, default=defaults.val_images)
    parser.add_argument("--validate-every", type=int, default=defaults.validate_every)
    parser.add_argument("--checkpoint-every", type=int, default=defaults.checkpoint_every)
    parser.add_argument("--seed", type=int, default=defaults.seed)
    parser.add_argument("--threads", type=int, default=defaults.threads, help="torch CPU threads")
    parser.add_argument("--resume", action="store_true", help="continue from RUN/checkpoint.pt")
    parser.add_argument("--export-checkpoint", action="store_true",
                        help="only write RUN/checkpoint.pt's weights as RUN/proposer_lite0.safetensors")
    parser.add_argument("--objectness", action="store_true",
                        help="train the objectness score of the proposals (train_proposer/objectness.py)")
    parser.add_argument("--images", type=int, default=0, help="with --objectness: training images (0: all)")
    parser.add_argument("--mosaics", type=int, default=100,
                        help="with --objectness: 2x2 mosaics of training images added to them")
    parser.add_argument("--weights", type=Path, help="with --objectness: the network (default: the shipped one)")
    parser.add_argument("--verbose", action="store_true", help="show the full trace on errors")


def run(args: argparse.Namespace) -> int:
    from ..train_proposer.train import TrainConfig, export_checkpoint, train

    if args.export_checkpoint:
        print(export_checkpoint(args.out))
        return 0
    if args.objectness:
        from ..train_proposer.objectness import ObjectnessConfig, train_objectness

        config = ObjectnessConfig(images=args.images, mosaics=args.mosaics, val_every=args.val_every, seed=args.seed)
        figures = train_objectness(args.data, args.out, config, args.weights)
        print(f"{args.out / 'proposer_objectness.safetensors'}: validation mask AP50 heuristic "
              f"{figures['val_heuristic_ap50']:.3f} -> objectness {figures['val_objectness_ap50']:.3f}, recall50 "
              f"{figures['val_heuristic_recall50']:.3f} -> {figures['val_objectness_recall50']:.3f}")
        return 0

    config = TrainConfig(steps=args.steps, minutes=args.minutes, batch=args.batch, lr=args.lr, cache=args.cache,
                         warm_cache=args.warm_cache, val_every=args.val_every, val_images=args.val_images,
                         validate_every=args.validate_every, checkpoint_every=args.checkpoint_every,
                         seed=args.seed, threads=args.threads)
    final = train(args.data, args.out, config, resume=args.resume)
    print(f"{args.out / 'proposer_lite0.safetensors'}: validation mask AP50 {final['val_ap50']:.3f}, "
          f"recall50 {final['val_recall50']:.3f} on {final['val_images']} images")
    return 0
