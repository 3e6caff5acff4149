"""The simulated hand, pen, paper and touch; the writing environment; PPO; evaluation; export."""
