# Affordance head trained by the mask loss only; its embedding does not reach the action head.
source: implicit
