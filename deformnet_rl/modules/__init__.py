"""DeformNet TensorDict modules."""
