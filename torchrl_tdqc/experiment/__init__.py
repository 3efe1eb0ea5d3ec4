"""The experiment layer: what runs the library's parts as the paper's experiments (entry points first)."""
