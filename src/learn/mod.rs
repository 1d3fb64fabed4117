//! Learning: MLPs, the reward ensemble (Bradley–Terry), PPO, rollouts, query selection, label schedule, simulated teachers.
