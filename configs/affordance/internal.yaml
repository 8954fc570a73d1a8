# The paper: predicted logits G_t -> mask pooling -> r_t appended to H_t.
source: internal
