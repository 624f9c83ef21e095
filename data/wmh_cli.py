"""`wh0 wmh ...`: WM-H construction tooling: instructions, stats, prompts, guides, plan, dynamics, ea-frames, ingest."""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np


def _floats(text: str, n: int) -> tuple[float, ...]:
    vals = tuple(float(v) for v in text.split(","))
    if len(vals) != n:
        raise argparse.ArgumentTypeError(f"expected {n} comma-separated numbers, got {text!r}")
    return vals


def _guide_cfg(args):
    from wh0_jax.data import wmh_editing
    kw = {}
    if args.area_fraction is not None:
        kw["area_fraction"] = args.area_fraction
    if args.region is not None:
        kw["region"] = _floats(args.region, 4)
    return wmh_editing.GuideConfig(**kw)


def _prompts(args):
    from wh0_jax.data import wmh_prompts
    return wmh_prompts.load_prompts(args.templates) if getattr(args, "templates", None) else wmh_prompts.WmhPrompts()


def _write_json(path: str | Path, obj) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(obj, indent=2) + "\n")
    os.replace(tmp, path)


def _expander(args):
    from wh0_jax.data import wmh_llm
    if args.llm == "offline":
        return None, "offline"
    if args.llm == "openai":
        if not args.llm_url or not args.llm_model:
            raise SystemExit("wh0 wmh instructions: --llm openai needs --llm-url and --llm-model")
        llm = wmh_llm.openai_llm(args.llm_url, args.llm_model, api_key=os.environ.get(args.api_key_env))
    else:
        if not args.llm_model:
            raise SystemExit("wh0 wmh instructions: --llm transformers needs --llm-model")
        llm = wmh_llm.transformers_llm(args.llm_model)
    return wmh_llm.LLMExpander(llm, prompts=_prompts(args)), args.llm_model


def cmd_instructions(args) -> int:
    from wh0_jax.data import wmh_instructions as wi
    expander, name = _expander(args)
    cfg = wi.InstructionConfig(min_usage=args.min_usage)
    with wi.InstructionDB(args.db) as db:
        gen = wi.InstructionGenerator(db, cfg, seed=args.seed, expander=expander, expander_name=name)
        rows = gen.generate(args.n)
        s = wi.db_stats(db)
        if args.out:
            tmp = Path(args.out).with_name(f".{Path(args.out).name}.tmp")
            tmp.write_text("".join(r["text"] + "\n" for r in db.instructions()))
            os.replace(tmp, args.out)
        failures = sum(len(e["failures"]) for e in db.expansions())
    print(f"{args.db}: +{len(rows)} instructions ({s['samples']} total), vocabulary {s['noun_vocabulary']} nouns / "
          f"{s['adjective_vocabulary']} adjectives, {s['expansions']} expansions ({failures} malformed LLM answers), "
          f"noun h-index {s['noun_h_index']}, adjective h-index {s['adjective_h_index']}")
    return 0


def cmd_stats(args) -> int:
    from wh0_jax.data import wmh_instructions as wi, wmh_llm
    if not args.db and not args.text:
        raise SystemExit("wh0 wmh stats: give --db FILE and/or --text FILE")
    out = {}
    if args.db:
        if not Path(args.db).exists():
            raise SystemExit(f"wh0 wmh stats: {args.db}: no such database")
        with wi.InstructionDB(args.db) as db:
            out["db"] = wi.db_stats(db)
            nouns, adjs = list(db.word_counts("noun")), list(db.word_counts("adjective"))
    else:
        nouns, adjs = list(wmh_llm.OFFLINE_NOUNS), list(wmh_llm.OFFLINE_ADJECTIVES)
    if args.text:
        lines = [ln.strip() for ln in Path(args.text).read_text().splitlines() if ln.strip()]
        out["text"] = wi.text_stats(lines, nouns, adjs)
    for where, s in out.items():
        print(f"{where}: {s['samples']} samples, {s['nouns']} nouns, {s['adjectives']} adjectives, "
              f"noun h-index {s['noun_h_index']}, adjective h-index {s['adjective_h_index']}")
    if args.json:
        _write_json(args.json, out)
    return 0


def cmd_prompts(args) -> int:
    from wh0_jax.data import wmh_prompts
    p = _prompts(args)
    pos, neg = wmh_prompts.ea_edit_prompts(p)
    out = {"vlm_dynamics": wmh_prompts.vlm_dynamics_prompt(args.instruction, args.hand, p),
           "i2v": wmh_prompts.i2v_prompt(args.instruction, args.hand, args.dynamics or "", p),
           "ea_edit": pos, "ea_negative": neg}
    if args.object:
        out["scene_edit"] = [wmh_prompts.scene_edit_prompt(o, p) for o in args.object]
    print(json.dumps(out, indent=2))
    return 0


def cmd_guides(args) -> int:
    import cv2
    from wh0_jax.data import wmh_editing
    img = cv2.imread(args.image)
    if img is None:
        raise SystemExit(f"wh0 wmh guides: {args.image}: cannot read image")
    cfg = _guide_cfg(args)
    steps = wmh_editing.plan_scene_edits(img.shape[:2], args.object, np.random.default_rng(args.seed), cfg,
                                         _prompts(args))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for k, s in enumerate(steps):
        drawn = wmh_editing.draw_guides(img, np.array([s.rect]), cfg)
        tmp = out / f".guide_{k}.tmp.png"
        cv2.imwrite(str(tmp), drawn)
        os.replace(tmp, out / f"guide_{k}.png")
    _write_json(out / "edits.json", {"image": args.image, "seed": args.seed,
                                     "edits": [{"object": s.object, "rect": list(s.rect), "prompt": s.prompt,
                                                "guide": f"guide_{k}.png"} for k, s in enumerate(steps)]})
    print(f"{out}: {len(steps)} guide images and edits.json")
    return 0


def _scene_list(scene_dir: str) -> list[tuple[str, tuple[int, int]]]:
    import cv2
    names = sorted(p for p in os.listdir(scene_dir) if p.lower().endswith((".png", ".jpg", ".jpeg")))
    scenes = []
    for name in names:
        img = cv2.imread(os.path.join(scene_dir, name))
        if img is None:
            raise SystemExit(f"wh0 wmh plan: {os.path.join(scene_dir, name)}: cannot read image")
        scenes.append((name, img.shape[:2]))
    if not scenes:
        raise SystemExit(f"wh0 wmh plan: {scene_dir}: no .png / .jpg scene images")
    return scenes


def cmd_plan(args) -> int:
    import cv2
    from wh0_jax.data import wmh_ea, wmh_editing, wmh_instructions as wi, wmh_manifest
    with wi.InstructionDB(args.db) as db:
        rows = db.instructions()
        nouns, adjs = list(db.word_counts("noun")), list(db.word_counts("adjective"))
        # the vocabulary's origin: the initial offline words plus every expander that added some
        llms = {"offline"} | {e["source"] for e in db.expansions() if e["nouns"] or e["adjectives"]}
    rows = rows[args.start:args.start + args.n] if args.n else rows[args.start:]
    if not rows:
        raise SystemExit(f"wh0 wmh plan: {args.db}: no instructions from index {args.start}")
    rng = np.random.default_rng([args.seed, 1 << 20])
    distractors = sorted({wmh_editing.object_phrase(adjs[int(rng.integers(len(adjs)))], n) for n in nouns})
    scenes = _scene_list(args.scenes)
    cfg = _guide_cfg(args)
    entries = wmh_manifest.plan_episodes(
        rows, scenes, seed=args.seed, hand=args.hand, distractors=distractors, num_distractors=args.distractors,
        models=wmh_manifest.ModelNames(instruction_llm=args.instruction_llm or "+".join(sorted(llms))), guide=cfg,
        ea=wmh_ea.EAConfig(interval=args.ea_interval, offset=args.ea_offset), prompts=_prompts(args),
        start_index=args.start)
    out = Path(args.out)
    wmh_manifest.write_manifest(out / "manifest.jsonl", entries)
    if args.guides:
        (out / "guides").mkdir(parents=True, exist_ok=True)
        for e in entries:
            img = cv2.imread(os.path.join(args.scenes, e["scene_image"]))
            name = f"{e['episode_id']}_0.png"  # later objects are drawn on the previous edit's output
            tmp = out / "guides" / f".{name}.tmp.png"
            cv2.imwrite(str(tmp), wmh_editing.draw_guides(img, np.array([e["edits"][0]["rect"]]), cfg))
            os.replace(tmp, out / "guides" / name)
    print(f"{out / 'manifest.jsonl'}: {len(entries)} episodes on {len(scenes)} scenes")
    return 0


def cmd_dynamics(args) -> int:
    from wh0_jax.data import wmh_manifest
    entries = wmh_manifest.read_manifest(args.manifest)
    answers = json.loads(Path(args.answers).read_text())
    if not isinstance(answers, dict):
        raise SystemExit(f"wh0 wmh dynamics: {args.answers}: expected a JSON object {{episode_id: description}}")
    ids = {e["episode_id"] for e in entries}
    unknown = sorted(set(answers) - ids)
    if unknown:
        raise SystemExit(f"wh0 wmh dynamics: {args.answers}: episodes not in {args.manifest}: {unknown[:5]}")
    entries = [wmh_manifest.record_dynamics(e, answers[e["episode_id"]]) if e["episode_id"] in answers else e
               for e in entries]
    wmh_manifest.write_manifest(args.manifest, entries)
    print(f"{args.manifest}: dynamics recorded for {len(answers)} of {len(entries)} episodes")
    return 0


def cmd_ea_frames(args) -> int:
    from wh0_jax.data import wmh_ea
    cfg = wmh_ea.EAConfig(interval=args.interval, offset=args.offset)
    if args.video:
        if not args.out:
            raise SystemExit("wh0 wmh ea-frames: --video needs --out DIR")
        jobs = wmh_ea.export_ea_frames(args.video, args.out, cfg)
        _write_json(Path(args.out) / "ea_jobs.json", {"video": args.video, "interval": cfg.interval,
                                                      "offset": cfg.offset, "jobs": jobs})
        print(f"{args.out}: {len(jobs)} frames and ea_jobs.json")
    elif args.num_frames is not None:
        print(json.dumps(wmh_ea.ea_frames(args.num_frames, cfg).tolist()))
    else:
        raise SystemExit("wh0 wmh ea-frames: give --video FILE --out DIR or --num-frames N")
    return 0


def cmd_ingest(args) -> int:
    from wh0_jax.data import wmh_ingest
    qcfg = wmh_ingest.QualityConfig(max_wrist_speed=args.max_wrist_speed,
                                    max_missing_fraction=args.max_missing_fraction)
    report = wmh_ingest.ingest_generated(args.generated, args.out, manifest=args.manifest, cfg=qcfg,
                                         source=args.source, frames_as=args.frames_as)
    report_path = args.report or os.path.join(args.out, "ingest_report.json")
    _write_json(report_path, report)
    kept = [r for r in report["episodes"] if r["kept"]]
    print(f"{args.out}: {len(kept)} of {len(report['episodes'])} episodes kept; report {report_path}")
    for r in report["episodes"]:
        if not r["kept"]:
            print(f"  dropped {r['episode_id']}: {'; '.join(r['reasons'])}")
    return 0


def cmd_ingest_ea(args) -> int:
    from wh0_jax.data import wmh_ea, wmh_ingest
    folder, entry = wmh_ingest.ingest_ea(args.wmh, args.edited, args.out,
                                         wmh_ea.EAConfig(interval=args.interval, offset=args.offset))
    if folder is None:
        print(f"dropped {entry['episode_id']}: {'; '.join(entry['reasons'])}", file=sys.stderr)
        return 1
    print(f"{folder}: {entry['frames']} robot-hand frames")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="wh0 wmh", description=__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)

    p = sub.add_parser("instructions", help="generate balanced, unique instructions into a SQLite database")
    p.add_argument("--n", type=int, required=True)
    p.add_argument("--db", required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--min-usage", type=int, default=3, help="expand the vocabulary once every word is used this often")
    p.add_argument("--llm", choices=("offline", "openai", "transformers"), default="offline")
    p.add_argument("--llm-url", help="OpenAI-compatible base URL (…/v1)")
    p.add_argument("--llm-model", help="model name at the endpoint, or a local transformers model")
    p.add_argument("--api-key-env", default="OPENAI_API_KEY", help="environment variable holding the API key")
    p.add_argument("--templates", help="JSON file overriding prompt templates")
    p.add_argument("--out", help="also write every instruction of the database, one per line")
    p.set_defaults(fn=cmd_instructions)

    p = sub.add_parser("stats", help="noun / adjective h-index of a database and/or a text file of instructions")
    p.add_argument("--db")
    p.add_argument("--text", help="one instruction per line; words matched against the db (or offline) vocabulary")
    p.add_argument("--json", help="write the statistics here")
    p.set_defaults(fn=cmd_stats)

    p = sub.add_parser("prompts", help="print the filled prompts for one instruction")
    p.add_argument("--instruction", required=True)
    p.add_argument("--hand", choices=("left", "right"), default="right")
    p.add_argument("--dynamics", help="the VLM's dynamics description, appended to the video prompt")
    p.add_argument("--object", action="append", help="object to insert (repeatable)")
    p.add_argument("--templates")
    p.set_defaults(fn=cmd_prompts)

    for name, fn, text in (("guides", cmd_guides, "draw guide rectangles for inserting objects into one image"),
                           ("plan", cmd_plan, "plan episodes from a database and scene images: a job manifest")):
        p = sub.add_parser(name, help=text)
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--area-fraction", type=float, help="rectangle area / image area")
        p.add_argument("--region", help="reachable region x0,y0,x1,y1 as fractions of the image")
        p.add_argument("--templates")
        p.add_argument("--out", required=True)
        p.set_defaults(fn=fn)
        if name == "guides":
            p.add_argument("--image", required=True)
            p.add_argument("--object", action="append", required=True, help="object phrase (repeatable)")
        else:
            p.add_argument("--db", required=True)
            p.add_argument("--scenes", required=True, help="folder of workspace images from the deployment camera")
            p.add_argument("--n", type=int, default=0, help="episodes to plan (0: all instructions)")
            p.add_argument("--start", type=int, default=0, help="first instruction (and episode index)")
            p.add_argument("--hand", choices=("left", "right", "random"), default="right")
            p.add_argument("--distractors", type=int, default=0, help="extra objects per scene")
            p.add_argument("--ea-interval", type=int, default=8)
            p.add_argument("--ea-offset", type=int, default=4)
            p.add_argument("--instruction-llm", help="recorded in the manifest (default: from the database)")
            p.add_argument("--guides", action="store_true", help="also write each episode's first guide image")

    p = sub.add_parser("dynamics", help="record VLM dynamics descriptions ({episode_id: text} JSON) in a manifest")
    p.add_argument("--manifest", required=True)
    p.add_argument("--answers", required=True)
    p.set_defaults(fn=cmd_dynamics)

    p = sub.add_parser("ea-frames", help="frames for robot-hand editing: indices, or JPEGs from a video")
    p.add_argument("--interval", type=int, default=8)
    p.add_argument("--offset", type=int, default=4)
    p.add_argument("--num-frames", type=int)
    p.add_argument("--video")
    p.add_argument("--out")
    p.set_defaults(fn=cmd_ea_frames)

    p = sub.add_parser("ingest", help="generated videos + hand reconstruction -> WM-H episode folders")
    p.add_argument("--generated", required=True, help="folder of <episode_id>/{video.mp4, hands.npz}")
    p.add_argument("--out", required=True)
    p.add_argument("--manifest", help="job manifest: instruction and hand of each episode")
    p.add_argument("--source", choices=("wmh", "wmh_ea"), default="wmh")
    p.add_argument("--frames-as", choices=("video", "jpeg"), default="video")
    p.add_argument("--max-wrist-speed", type=float, default=2.0, help="m/s; faster steps are implausible jumps")
    p.add_argument("--max-missing-fraction", type=float, default=0.2)
    p.add_argument("--report", help="where the JSON report goes (default OUT/ingest_report.json)")
    p.set_defaults(fn=cmd_ingest)

    p = sub.add_parser("ingest-ea", help="robot-hand edited frames + an ingested WM-H episode -> a WM-H-EA episode")
    p.add_argument("--wmh", required=True, help="the ingested WM-H episode folder")
    p.add_argument("--edited", required=True, help="folder of edited frame_{t:06d}.jpg")
    p.add_argument("--out", required=True)
    p.add_argument("--interval", type=int, default=8)
    p.add_argument("--offset", type=int, default=4)
    p.set_defaults(fn=cmd_ingest_ea)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    return int(args.fn(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
