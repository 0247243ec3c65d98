"""Evaluation: the benchmark metrics (`metrics`) and the HMC baseline sampler (`hmc`)."""
