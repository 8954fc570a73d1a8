dim: 32
num_heads: 4
mlp_dim: 64
