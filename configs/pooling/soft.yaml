# Dense soft pooling: weights = sigmoid(G) / sum sigmoid(G) over all patches; differentiable.
name: soft
