"""`wh0 data SUBCOMMAND`: demo, convert-wmh, convert-teleop, stats, inspect."""
from __future__ import annotations

import argparse
import json
import sys


def _demo(args) -> int:
    from wh0_jax.data.demo import build_demo

    counts = None
    if args.episodes is not None:  # a small demo, e.g. for a quick check that training runs
        if args.episodes < 1:
            raise SystemExit(f"wh0 data demo: --episodes must be at least 1, got {args.episodes}")
        counts = {split: {"wmh": args.episodes, "teleop": args.episodes} for split in ("train", "eval")}
    build_demo(args.out, seed=args.seed, image_size=args.image_size, counts=counts, overwrite=True, verbose=True)
    return 0


def _json_arg(text: str | None, flag: str):
    if not text:
        return None
    try:
        value = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"{flag}: not valid JSON ({e}): {text}") from e
    if not isinstance(value, dict):
        raise ValueError(f"{flag}: expected a JSON object, got {text}")
    return value


def _convert(args, source: str) -> int:
    from wh0_jax.data.convert import convert

    lerobot = None
    if args.format == "lerobot":
        lerobot = {"columns": _json_arg(args.columns, "--columns"), "camera": args.camera,
                   "meta": _json_arg(args.meta, "--meta"), "wrist_hook": args.wrist_hook}
    convert(args.inputs, args.out, source=source, fmt=args.format, split=args.split, image_size=args.image_size,
            stats=args.stats, tokenizer=args.tokenizer, shard_size=args.shard_size, video_root=args.video_root,
            lerobot=lerobot, framing=args.framing, chunk_rule=args.chunk_rule, verbose=True)
    return 0


def _stats(args) -> int:
    from wh0_jax.data.convert import compute_dataset_stats

    stats, counts = compute_dataset_stats(args.data_dir, split=args.split, sources=tuple(args.sources),
                                          out=args.out)
    print(json.dumps({"written": args.out or "(dataset stats.json)", "counts": counts}, indent=1))
    return 0


def _inspect(args) -> int:
    from wh0_jax.data.inspect_data import inspect_dataset

    report = inspect_dataset(args.data_dir, split=args.split, out_dir=args.out, num=args.num, seed=args.seed)
    print(json.dumps(report, indent=1))
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(prog="wh0 data", description=__doc__)
    sub = p.add_subparsers(dest="cmd", required=True)

    d = sub.add_parser("demo", help="write the procedural demo dataset")
    d.add_argument("--out", required=True, help="dataset directory to write")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--image-size", type=int, default=112, help="stored image side (the demo config's 112)")
    d.add_argument("--episodes", type=int, default=None, metavar="N",
                   help="N WM-H and N teleop episodes per split (default: the full demo, 1536 + 384 train, 96 + 32 "
                        "eval)")
    d.set_defaults(fn=_demo)

    for name, source, fmts in (("convert-wmh", "wmh", ("folder", "vitra")),
                               ("convert-teleop", "teleop", ("folder", "lerobot"))):
        c = sub.add_parser(name, help=f"convert {source} episodes to shards")
        c.add_argument("inputs", nargs="+", help="episode folders (or their parent), VITRA .npy files, or a "
                                                 "LeRobot dataset root")
        c.add_argument("--out", required=True, help="dataset directory (created or extended)")
        c.add_argument("--format", choices=fmts, default=fmts[0])
        c.add_argument("--split", default="train")
        c.add_argument("--image-size", type=int, default=224, help="stored image side (paper: 224)")
        c.add_argument("--stats", default=None, help="statistics JSON to record in the manifest (e.g. VITRA's)")
        c.add_argument("--tokenizer", default=None, help="tokenizer directory to copy into the dataset")
        c.add_argument("--shard-size", type=int, default=4096)
        c.add_argument("--video-root", default=None, help="vitra: folder of <video_name>.mp4 files")
        c.add_argument("--framing", choices=("vitra", "center_crop"), default=None,
                       help="stored images and FoVs: the whole frame squashed (vitra: the paper configs and "
                            "--init-vitra runs) or the centre crop; default: vitra for --format vitra, else "
                            "center_crop (data/README.md)")
        c.add_argument("--chunk-rule", choices=("vitra", "episode_end"), default=None,
                       help="action-chunk window / mask rule; default: vitra for --format vitra, else "
                            "episode_end (data/README.md)")
        c.add_argument("--columns", default=None,
                       help='lerobot: JSON {"right_transl": "<column>" or "<column>[a:b]", ...}')
        c.add_argument("--camera", default=None, help="lerobot: video feature key (default: the first)")
        c.add_argument("--meta", default=None, help='lerobot: JSON like a meta.json ({"intrinsics": ...})')
        c.add_argument("--wrist-hook", default=None, help="lerobot: module:function (or file.py:function) "
                                                          "computing the wrist pose per frame (data/README.md)")
        c.set_defaults(fn=lambda a, s=source: _convert(a, s))

    s = sub.add_parser("stats", help="compute normalisation stats from a dataset's human data (no image decode)")
    s.add_argument("data_dir")
    s.add_argument("--split", default="train")
    s.add_argument("--sources", nargs="+", default=["wmh"], help="sources to compute from (paper: WM-H)")
    s.add_argument("--out", default=None, help="output JSON (default: the dataset's stats.json + manifest)")
    s.set_defaults(fn=_stats)

    i = sub.add_parser("inspect", help="counts, a contact sheet PNG with trajectories, per-dim histograms")
    i.add_argument("data_dir")
    i.add_argument("--split", default="train")
    i.add_argument("--out", default="inspect", help="folder for contact_sheet.png, histograms.png, report.json")
    i.add_argument("--num", type=int, default=16, help="samples on the contact sheet")
    i.add_argument("--seed", type=int, default=0)
    i.set_defaults(fn=_inspect)

    args = p.parse_args(argv)
    return int(args.fn(args) or 0)
