# GR00T-style DiT-B: 16 layers, width 768, 12 heads, output 1024, 32 future tokens.
hidden_dim: 768
num_layers: 16
num_heads: 12
output_dim: 1024
num_future_tokens: 32
