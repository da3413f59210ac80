"""p2net: a slim P2-Net trainer that reads p2data shards (through p2data.schema only)."""
