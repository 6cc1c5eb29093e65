"""`edge-pred train`: fit LaneAttention on the train split, one validation line per epoch, checkpoints in --out.

Every complete track of a frame is a target (agents=all, the paper's every-vehicle-as-focal augmentation);
batches are whole frames joined by `concat_batches`, about --batch-size targets each. Adam at --lr, divided by
10 for the last --low-lr-epochs epochs (the paper: 1e-2 for ~50 epochs, then 1e-3 for ~5). Seeded: the
same command gives the same weights. Under `torchrun` (WORLD_SIZE > 1) the batches of an epoch are shared
between the processes and the gradients averaged by DistributedDataParallel (gloo on CPU).

--velocities backward trains (and validates) on the causal backward differences of the positions in place of
the data's given velocities (edge_pred.data.shards), as serve derives them; the meta records the choice.
--lane-horizon sets how far ahead the candidate lanes reach (that many seconds at the agent's speed, x
edge_pred.maps.HORIZON_MARGIN); the meta records it, and serve and eval look lanes up with the model's.

Outputs: OUT/model.pt (final weights, config, meta with validation metrics and training time, and what the model
is trained for, which export copies into the manifest: max_lanes, lane_horizon_s, min_history, classes) and
OUT/last.pt (the same plus optimizer state, for --resume), rewritten after every epoch.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from dataclasses import asdict
from pathlib import Path

from edge_pred.contract import MIN_MODEL_HISTORY, TARGET_CLASSES

log = logging.getLogger(__name__)


def load_shards(args: argparse.Namespace, spec: str, split: str, stride: int) -> list:
    """The frame shards (edge_pred.data.shards) of a data spec's split, the held-out locations left out (any spec
    may lack them: check_holdout_locations checks that one has each)."""
    from edge_pred.data import LoadReport, scene_sources
    from edge_pred.data.shards import ExtractSettings, build_shards, default_cache_dir

    report = LoadReport()
    sources = [s for s in scene_sources(spec, split, args.map_dir) if s.location not in args.holdout_location]
    settings = ExtractSettings(stride, "all", args.max_lanes, args.velocities, args.lane_horizon)
    shards = build_shards(sources, settings, args.cache_dir or default_cache_dir(), report, f"frames {split}")
    frames, targets = sum(s.num_frames for s in shards), sum(int(s.targets.sum()) for s in shards)
    log.info("%s/%s: %d shards, %d frames, %d targets, %d skipped", spec, split, len(shards), frames, targets, len(report.skipped))
    return shards


def check_holdout_locations(args: argparse.Namespace) -> None:
    """ValueError when a --holdout-location is a location of neither --data nor --extra-data."""
    from edge_pred.data import scene_sources

    scene_sources("+".join([args.data, *args.extra_data]), "all", args.map_dir, exclude=tuple(args.holdout_location))


def validate(model, shards: list, lane_maps: list):
    """MetricSummary (edge_pred.metrics) of the model on the validation shards (each with its scene's lane map),
    all targets and NS."""
    from edge_pred.data.shards import read_shard
    from edge_pred.metrics import MetricAccumulator, summarize
    from edge_pred.model.predictor import predict_with_model

    model.eval()
    acc = MetricAccumulator()
    for shard, lane_map in zip(shards, lane_maps):
        for frame in read_shard(shard.path):
            acc.add_frame(predict_with_model(model, frame.features), frame, lane_map)
    model.train()
    errors, ns = acc.errors()
    return summarize(errors), summarize(errors.subset(ns))


def _objective(model, displacement_weight: float):
    """An nn.Module whose forward is the training loss (DistributedDataParallel wraps forward)."""
    import torch

    from edge_pred.model.losses import lane_attention_loss

    class TrainingObjective(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.model = model

        def forward(self, inputs, targets, target_lane, future):
            out = self.model.forward_train(**inputs, target_lane=target_lane, targets=targets)
            parts = lane_attention_loss(out, inputs["lane_mask"][targets], target_lane, future, displacement_weight)
            return parts.total, parts.lane, parts.position, parts.speed

    return TrainingObjective()


def _distributed() -> tuple[int, int]:
    """(rank, world size); initialises the gloo process group under torchrun."""
    import torch.distributed as dist

    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("gloo")
    return (dist.get_rank(), world) if world > 1 else (0, 1)


def _epoch_groups(shards: list, batch_size: int, seed: int, epoch: int, rank: int, world: int) -> list[list]:
    """This process's batches ((shard, frame) pairs) of one epoch; every process gets the same number."""
    from edge_pred.data.shards import epoch_batches

    groups = epoch_batches(shards, batch_size, seed, epoch)
    usable = len(groups) - len(groups) % world
    if usable == 0:
        raise ValueError(f"{len(groups)} batch(es) cannot be shared by {world} processes; lower --batch-size")
    return groups[rank:usable:world]


def train(args: argparse.Namespace) -> Path:
    """Train; returns the path of the final checkpoint (OUT/model.pt)."""
    import torch
    from torch.nn.parallel import DistributedDataParallel
    from tqdm import tqdm

    from edge_pred.data.shards import ShardReader
    from edge_pred.model.batch import collate
    from edge_pred.model.checkpoint import load_checkpoint, load_training_state, save_checkpoint
    from edge_pred.model.lane_attention import LaneAttention, LaneAttentionConfig

    rank, world = _distributed()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    if args.resume:
        model, config, meta = load_checkpoint(args.resume)
        model.train()
    else:
        config = LaneAttentionConfig.for_variant(
            args.variant, args.hidden, args.speed_hypotheses, args.lane_dim, args.decode_lanes, args.decoder
        )
        meta = {}
        model = LaneAttention(config)
    objective = _objective(model, args.displacement_weight)
    step = DistributedDataParallel(objective) if world > 1 else objective
    optimizer = torch.optim.Adam(model.parameters(), lr=args.lr)
    start_epoch, spent = 0, 0.0
    if args.resume:
        state = load_training_state(args.resume)
        optimizer.load_state_dict(state["optimizer"])
        start_epoch, spent = state["epoch"] + 1, state["train_time_s"]

    t_data = time.perf_counter()
    extra_stride = args.extra_stride or args.stride
    train_shards = load_shards(args, args.data, "train", args.stride)
    train_shards += [s for spec in args.extra_data for s in load_shards(args, spec, "train", extra_stride)]
    val_shards = load_shards(args, args.data, "val", args.val_stride) if rank == 0 else []
    val_maps = [s.source.load().lane_map for s in val_shards]
    reader = ShardReader(train_shards)
    data_time = time.perf_counter() - t_data
    train_targets = sum(int(s.targets.sum()) for s in train_shards)

    out_model, out_last = args.out / "model.pt", args.out / "last.pt"
    for epoch in range(start_epoch, args.epochs):
        t_epoch = time.perf_counter()
        lr = args.lr * (0.1 if epoch >= args.epochs - args.low_lr_epochs else 1.0)
        for group in optimizer.param_groups:
            group["lr"] = lr
        groups = _epoch_groups(train_shards, args.batch_size, args.seed, epoch, rank, world)
        bar = tqdm(groups, desc=f"epoch {epoch + 1}/{args.epochs}", unit="batch", file=sys.stderr, disable=rank != 0)
        for pairs in bar:
            batch = collate(reader.frames(pairs))
            total, lane, position, speed = step(batch.inputs, batch.targets, batch.target_lane, batch.future)
            optimizer.zero_grad()
            total.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
            optimizer.step()
            bar.set_postfix(loss=f"{total.item():.3f}", lane=f"{lane.item():.3f}", nll=f"{position.item():.3f}")
        spent += time.perf_counter() - t_epoch
        if rank != 0:
            continue
        val_all, val_ns = validate(model, val_shards, val_maps)
        k6, ns6 = val_all.k6, val_ns.k6
        log.info(
            "epoch %d/%d lr %.0e: val minADE6 %.3f minFDE6 %.3f MR6 %.3f | NS minFDE6 %.3f MR6 %.3f | FDE1 %.3f (%.0f s)",
            epoch + 1, args.epochs, lr, k6.minade, k6.minfde, k6.mr, ns6.minfde or 0.0, ns6.mr or 0.0, val_all.k1.fde, spent,
        )
        meta = {
            "variant": config.variant,
            "data": [args.data, *args.extra_data],
            "train_split": "train",
            "holdout_locations": list(args.holdout_location),
            "val_split": "val",
            "stride": args.stride,
            "extra_stride": extra_stride,
            "train_targets": train_targets,
            "seed": args.seed,
            "epochs": epoch + 1,
            "batch_size": args.batch_size,
            "lr": args.lr,
            "low_lr_epochs": args.low_lr_epochs,
            "max_lanes": args.max_lanes,
            "velocities": args.velocities,
            "lane_horizon_s": args.lane_horizon,
            "min_history": MIN_MODEL_HISTORY,
            "classes": list(TARGET_CLASSES),
            "world_size": world,
            "train_time_s": round(spent, 1),
            "data_time_s": round(data_time, 1),
            "command": " ".join(["edge-pred", "train", *sys.argv[1 + (sys.argv[1:2] == ["train"]) :]]),
            "val": asdict(val_all),
            "val_ns": asdict(val_ns),
        }
        save_checkpoint(out_model, model, config, meta)
        save_checkpoint(out_last, model, config, meta, {"optimizer": optimizer.state_dict(), "epoch": epoch, "train_time_s": spent})
    if world > 1:
        torch.distributed.barrier()
        torch.distributed.destroy_process_group()
    return out_model


def run(args: argparse.Namespace) -> int:
    try:
        check_holdout_locations(args)
    except (ValueError, OSError) as exc:
        log.error("%s", exc)
        return 2
    path = train(args)
    log.info("wrote %s", path)
    return 0


def main(argv: list[str] | None = None) -> int:
    """`python -m edge_pred.train ...`: the train command alone, e.g. under `torchrun -m edge_pred.train`."""
    from edge_pred.cli import train_arguments

    parser = argparse.ArgumentParser(prog="edge-pred train", description=__doc__.splitlines()[0])
    train_arguments(parser)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
