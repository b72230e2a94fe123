"""Models and losses of oprl; depends on torch, tensordict and torchrl only."""
