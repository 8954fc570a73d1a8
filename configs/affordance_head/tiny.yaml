num_queries: 4
dim: 32
num_layers: 2
num_heads: 4
mlp_dim: 64
