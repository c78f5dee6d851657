"""Stateless simulator worker: K environments, batched inference, fixed-length trajectory chunks over Zenoh."""
