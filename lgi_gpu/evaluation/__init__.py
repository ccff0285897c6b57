"""How a solve is judged: verification, error metrics, and the tuned baselines it is compared with."""
