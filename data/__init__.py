"""Data pipeline: episode readers, samples (state / action chunk / masks), shards, the demo dataset, the loader.

Public API:
    read_vitra_episode(path) -> episode          VITRA's released annotation .npy (episode dict: episode.py)
    make_sample(episode, t, stats=None, *, rule=None, framing=None) -> dict
                                                  state [212], state_mask, actions [16, 192], action_mask, fov,
                                                  instruction (chunk rules and framings: data/README.md)
    read_stats(path) / write_stats(path, stats)   normalisation stats (ours or VITRA's statistics JSON)
    build_demo(out_dir, seed=0, ...) -> out_dir   the procedural demo dataset
    read_episodes_meta(data_dir, split="eval")    demo episodes' target object and its camera-frame 3-D position
    make_loader(cfg, *, split, process_index, process_count, seed) -> Loader (get_state / set_state)
    load_stats_for(cfg) -> stats                  the stats the loader normalises with (save with checkpoints)
"""
from wh0_jax.data.demo import build_demo, read_episodes_meta
from wh0_jax.data.episode import denormalize_actions, fov_of, make_sample, new_episode, normalize, validate_episode
from wh0_jax.data.loader import BATCH_KEYS, Loader, load_stats_for, make_loader, stats_path_for, tokenizer_dir_for
from wh0_jax.data.records import BadRecordError, decode_sample, read_manifest
from wh0_jax.data.stats import read_stats, write_stats
from wh0_jax.data.vitra import read_vitra_episode

__all__ = [
    "BATCH_KEYS", "BadRecordError", "Loader", "build_demo", "decode_sample", "denormalize_actions", "fov_of",
    "load_stats_for", "make_loader", "make_sample", "new_episode", "normalize", "read_manifest", "read_stats",
    "read_episodes_meta", "read_vitra_episode", "stats_path_for", "tokenizer_dir_for", "validate_episode", "write_stats",
]
