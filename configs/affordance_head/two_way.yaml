# The paper's decoder: dim 256, 2 two-way layers, 8 heads; K=4 <AFF> queries per view.
num_queries: 4
dim: 256
num_layers: 2
num_heads: 8
mlp_dim: 1024
