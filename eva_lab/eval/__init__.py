"""Closed-loop evaluation: receding-horizon rollouts on paired held-out seeds (``rollout``),
success rates with Wilson intervals and paired comparisons (``stats``), and ``eva-lab eval``
(``cli``). docs/architecture.md, "Measurement rules"; paper Sec. 3.6."""
