"""Central learner: chunks from the bus → joint PPO update → versioned weights, checkpoints, metrics."""
