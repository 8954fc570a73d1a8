# Oracle: ground-truth masks condition the action head, at training and inference.
source: gt
