# Qwen3-VL-4B-Instruct (the paper's backbone). Weights and tokenizer come from a local folder:
#   backbone.pretrained_path=/models/Qwen3-VL-4B-Instruct   (or env AFFORDVLA_QWEN3VL_4B)
# The architecture fields below describe the same model, for dry runs with allow_random_init=true.
preset: qwen3vl_4b
pretrained_path: ${oc.env:AFFORDVLA_QWEN3VL_4B,null}
allow_random_init: false
text_hidden_size: 2560
text_intermediate_size: 9728
text_layers: 36
text_heads: 32
text_kv_heads: 8
text_head_dim: 128
mrope_section: [24, 20, 20]
rope_theta: 5000000.0
max_position_embeddings: 262144
# Qwen3-VL's vocabulary: a random-init build (dry runs, GPU benchmarks) counts its embedding
embedding_rows: 151936
vision_depth: 24
vision_hidden_size: 1024
vision_intermediate_size: 4096
vision_heads: 16
num_position_embeddings: 2304
deepstack_visual_indexes: [5, 11, 17]
