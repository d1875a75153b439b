"""Online RL algorithms used to produce behaviour data (SAC, vectorised over tasks)."""
