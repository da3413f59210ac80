"""The training items: the Dataset over shards (dataset), what an item does to its image and
points (augment), the seeded sampling of correspondences and of the epoch's order
(sampling), the batches (collate) and what keeps splits and sizes apart (provenance)."""
