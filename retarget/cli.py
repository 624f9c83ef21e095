"""`wh0 retarget robot-to-mano | mano-to-robot IN.npz OUT.npz`: convert whole arrays of frames.

robot-to-mano reads Inspire joint angles (key `q`, [..., 6] actuated or [..., 12]) and writes MANO poses (key
`pose`, [..., 48]; pose[:3] is the MANO wrist orientation in the Inspire hand frame). mano-to-robot reads MANO poses
(`pose`, [..., 48]) and writes actuated joint angles (`q`, [..., 6]) plus each frame's mean fingertip vector error
(`tip_error_m`). `--sequence` treats axis 0 as time: each frame warm-starts from (and is smoothed towards) the
previous one. Other arrays in IN are copied through unchanged.
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="wh0 retarget", description="Inspire hand <-> MANO retargeting on .npz files")
    sub = p.add_subparsers(dest="command", required=True)
    for name, key, out_key, text in (("robot-to-mano", "q", "pose", "Inspire joint angles -> MANO poses"),
                                     ("mano-to-robot", "pose", "q", "MANO poses -> Inspire joint angles")):
        s = sub.add_parser(name, help=text, description=text)
        s.add_argument("input", help="input .npz")
        s.add_argument("output", help="output .npz")
        s.add_argument("--hand", choices=("right", "left"), default="right")
        s.add_argument("--variant", default="dexurdf", help="Inspire config: dexurdf, unitree, or a .json path")
        s.add_argument("--key", default=key, help=f"input array (default {key!r})")
        s.add_argument("--out-key", default=out_key, help=f"output array (default {out_key!r})")
        s.add_argument("--batch", type=int, default=65536, help="frames per solver call")
        s.add_argument("--iters", type=int, default=None, help="solver iterations (default: the config's)")
        if name == "mano-to-robot":
            s.add_argument("--sequence", action="store_true", help="axis 0 is time: warm start frame to frame")
            s.add_argument("--mano", default=None, help="a real MANO_RIGHT.pkl / MANO_LEFT.pkl for the rest joints")
    return p


def _load(path: str, key: str, last: tuple[int, ...]) -> tuple[dict, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError) as e:
        raise SystemExit(f"wh0 retarget: cannot read {path}: {e}")
    if key not in data:
        raise SystemExit(f"wh0 retarget: {path} has no array {key!r} (arrays: {sorted(data)})")
    x = np.asarray(data[key], np.float32)
    if x.ndim < 1 or x.shape[-1] not in last:
        raise SystemExit(f"wh0 retarget: {path}[{key!r}] has shape {x.shape}; expected [..., {' or '.join(map(str, last))}]")
    return data, x


def _chunks(flat: np.ndarray, batch: int, fn) -> np.ndarray:
    return np.concatenate([np.asarray(fn(flat[i:i + batch])) for i in range(0, len(flat), batch)], 0)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    from . import inspire as ins
    from . import mano as mn
    from . import solve

    ins.load_config(args.variant)     # fail early on a bad variant
    t0 = time.perf_counter()
    if args.command == "robot-to-mano":
        data, x = _load(args.input, args.key, (6, 12))
        flat = x.reshape(-1, x.shape[-1])
        out = _chunks(flat, args.batch, lambda c: solve.inspire_to_mano(c, args.hand, variant=args.variant,
                                                                          iters=args.iters))
        data[args.out_key] = out.reshape(x.shape[:-1] + (48,)).astype(np.float32)
    else:
        data, x = _load(args.input, args.key, (48,))
        skel = mn.load_mano(args.mano, args.hand) if args.mano else None
        if args.sequence:
            q = np.asarray(solve.mano_to_inspire_sequence(x, args.hand, variant=args.variant, iters=args.iters,
                                                          skeleton=skel))
        else:
            flat = x.reshape(-1, 48)
            q = _chunks(flat, args.batch, lambda c: solve.mano_to_inspire(c, args.hand, variant=args.variant,
                                                                           iters=args.iters, skeleton=skel))
            q = q.reshape(x.shape[:-1] + (6,))
        data[args.out_key] = q.astype(np.float32)
        data["tip_error_m"] = np.asarray(solve.tip_error(x, q, args.hand, args.variant, skel), np.float32)
    n = int(np.prod(x.shape[:-1]))
    np.savez(args.output, **data)
    dt = time.perf_counter() - t0
    print(f"wh0 retarget {args.command}: {n} frames ({args.hand}, {args.variant}) in {dt:.1f} s -> {args.output}")
    if "tip_error_m" in data and args.command == "mano-to-robot":
        print(f"  mean fingertip vector error {1000 * float(np.mean(data['tip_error_m'])):.2f} mm")
    return 0


if __name__ == "__main__":
    sys.exit(main())
