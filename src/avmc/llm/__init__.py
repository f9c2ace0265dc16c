"""The LLM advisor (paper eqs. 10-12): Guidance, reward shaping, feedback and the backends."""
