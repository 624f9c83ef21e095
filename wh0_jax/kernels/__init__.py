"""The GPU kernels (Pallas / Triton) the model calls, each with the XLA path it equals off a GPU.

- `flash_attention`: the decoder's attention with Gemma's soft-cap, forward and backward, run per batch shard.
- `rms_norm`: Gemma's RMSNorm, its forward and backward as one kernel each.
- `layer_scan`: the training scan over a stack of identical layers (decoder, DiT) with residual buffers it
  allocates itself.
- `dit_attention`, `dit_block`, `dit_step`: the DiT's QK-norm attention, its whole blocks as four kernels, and
  each block as one persistent kernel, fused for sampling.
"""
