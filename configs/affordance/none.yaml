# Baseline: no <AFF> tokens, no affordance head; the action head sees H_t only.
source: none
