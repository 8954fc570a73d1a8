# Random-init Qwen3-VL small enough for CPU tests and the demo (~0.2M params).
preset: tiny
pretrained_path: null
allow_random_init: true
text_hidden_size: 64
text_intermediate_size: 128
text_layers: 2
text_heads: 4
text_kv_heads: 2
text_head_dim: 16
mrope_section: [4, 2, 2]
vision_depth: 2
vision_hidden_size: 32
vision_intermediate_size: 64
vision_heads: 4
num_position_embeddings: 64
deepstack_visual_indexes: [1]
image:
  resize_to: [128, 128]
