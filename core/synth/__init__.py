"""Synthetic sites and measuring against them: specs, clouds with known truth, evaluate, cloud comparison."""
