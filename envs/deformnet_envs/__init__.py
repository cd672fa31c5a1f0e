"""DeformNet task suite (gymnasium envs on simulator backends)."""
