hidden_dim: 64
num_layers: 4
num_heads: 4
output_dim: 64
num_future_tokens: 8
