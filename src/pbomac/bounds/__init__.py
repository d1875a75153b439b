"""The PAC-Bayes mathematics: closed-form KL terms and Theorem 1 (pure functions)."""
