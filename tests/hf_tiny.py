"""Small random transformers PaliGemma2 checkpoints and tokenizers for tests (no network)."""
from __future__ import annotations

from wh0_jax.hf import hf_config_dict
from wh0_jax.paligemma import PaliGemmaConfig

# head_dim (24) != width / heads (64 / 4 = 16), as in Gemma2; soft-cap on; the window never binds.
TINY = PaliGemmaConfig(image_size=28, patch_size=14, vision_width=32, vision_depth=2, vision_mlp=48, vision_heads=4,
                       vocab_size=300, width=64, depth=3, heads=4, kv_heads=2, head_dim=24, mlp=96,
                       query_pre_attn_scalar=24.0, attn_softcap=50.0, sliding_window=512,
                       dtype="float32", remat_policy="none")
IMAGE_TOKEN = 299


def save_tiny_hf(path: str, cfg: PaliGemmaConfig = TINY, seed: int = 0, dtype=None) -> "object":
    """Builds a random transformers PaliGemma2 with the architecture of `cfg`, saves it, returns the torch model."""
    import torch
    import transformers

    torch.manual_seed(seed)
    kw = hf_config_dict(cfg)
    text = transformers.Gemma2Config(**{k: v for k, v in kw["text_config"].items() if k != "model_type"})
    vision = transformers.SiglipVisionConfig(**kw["vision_config"])
    hf_cfg = transformers.PaliGemmaConfig(vision_config=vision, text_config=text, projection_dim=cfg.width,
                                          image_token_index=IMAGE_TOKEN)
    model = transformers.PaliGemmaForConditionalGeneration(hf_cfg).eval()
    with torch.no_grad():  # norms start at zero in transformers' init: make them matter
        for n, p in model.named_parameters():
            if "norm" in n and p.dim() == 1:
                p.normal_(0.0, 0.3)
    model.config.text_config._attn_implementation = "eager"
    if dtype is not None:
        model = model.to(dtype)
    model.save_pretrained(path)
    return model
