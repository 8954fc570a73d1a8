# Masks from an external segmenter (batch key `mask_key`) condition the action head.
source: external
