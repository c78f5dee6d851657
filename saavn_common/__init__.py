"""saavn: Sound Adversarial Audio-Visual Navigation as a distributed actor-learner service."""

__version__ = "0.1.0"
