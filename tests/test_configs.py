"""Configs: the registry, JSON round trip, overrides with clear errors."""
from __future__ import annotations

import pytest

from wh0_jax import configs


@pytest.mark.parametrize("name", configs.names())
def test_every_config_round_trips_through_json(name, tmp_path):
    cfg = configs.get(name)
    configs.save(cfg, str(tmp_path / "c.json"))
    assert configs.load(str(tmp_path / "c.json")) == cfg


def test_paper_numbers_are_the_defaults():
    cfg = configs.get("wh0_50k")
    o = cfg.optim
    assert (o.lr, o.weight_decay, o.b1, o.b2, o.grad_clip) == (1e-5, 0.1, 0.9, 0.95, 1.0)
    assert cfg.policy.repeats == 8 and cfg.policy.chunk == 16 and cfg.train.steps == 40000
    assert dict(cfg.data.mixture) == {"teleop": 0.28, "wmh_ea": 0.04, "wmh": 0.68}
    d = cfg.policy.diffusion
    assert (d.num_steps, d.sample_steps, d.cfg_scale) == (100, 10, 5.0)


def test_overrides_parse_values_by_field_type():
    cfg = configs.get("tiny")
    out = configs.override(cfg, {"train.steps": "7", "policy.backbone.extra_embed_scale": "none",
                                 "data.tokenizer": "None", "optim.lr": "1e-4", "policy.backbone.attn_softcap": "null"})
    assert out.train.steps == 7 and out.optim.lr == 1e-4
    assert out.policy.backbone.extra_embed_scale == "none"   # a Literal option, not Python None
    assert out.data.tokenizer is None and out.policy.backbone.attn_softcap is None
    with pytest.raises(ValueError, match="no config field 'stepz'"):
        configs.override(cfg, {"train.stepz": "1"})
    with pytest.raises(ValueError, match="policy.backbone.extra_embed_scale"):
        configs.override(cfg, {"policy.backbone.extra_embed_scale": "half"})
    with pytest.raises(KeyError, match="unknown config 'nope'"):
        configs.get("nope")
