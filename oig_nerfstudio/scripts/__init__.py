"""Command-line tools: the demo, text queries, export and the ablation scripts."""
