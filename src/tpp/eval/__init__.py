"""Closed-loop evaluation: episodes, runners, summaries and reports, the paper's experiments."""
