# Random-init Qwen3-VL at a few million parameters, the paper's 256 px / 16x16 patch grid.
preset: small
tokenizer_vocab_size: 1024
text_hidden_size: 256
text_intermediate_size: 768
text_layers: 4
text_heads: 8
text_kv_heads: 4
text_head_dim: 32
mrope_section: [8, 4, 4]
vision_depth: 4
vision_hidden_size: 128
vision_intermediate_size: 512
num_position_embeddings: 256
deepstack_visual_indexes: [1, 3]
