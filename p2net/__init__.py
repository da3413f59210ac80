"""p2net: a slim P2-Net trainer on p2data shards, in four rooms that import one way down:
model (the network, its input pyramid, the soft and hard detection), data (the training
items), train (recipes, loss, loop, checkpoints) and eval (features, metrics, p2net-eval,
localisation). It reads shards through p2data.schema and uses p2data's errors, config
field roles, geometry and progress; nothing of p2data imports it."""
