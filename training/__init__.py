"""Training data, the UVTA model and the policy runner."""
