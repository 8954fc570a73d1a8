# Hard region pooling: mean of patches with sigmoid(G) > threshold; no gradient to the mask.
name: hard
