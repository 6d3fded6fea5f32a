"""Small scripts run as separate processes by the multi-process tests, and the harness that runs them."""
