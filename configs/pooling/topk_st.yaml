# Sparse top-k straight-through pooling (the paper's choice): hard top-k forward,
# gradient through q = k * softmax(G / tau).
name: topk_st
