"""DeformNet TorchRL loss modules."""
