"""Training: the privileged PPO agent (`bevkit.train.ppo`)."""
