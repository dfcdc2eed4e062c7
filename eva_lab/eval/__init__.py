"""Closed-loop evaluation: receding-horizon episodes on paired held-out seeds (``rollout``, driving
the decision loop of ``eva_lab.loop``), success rates with Wilson intervals and paired comparisons
(``stats``), and ``eva-lab eval`` (``cli``). docs/architecture.md, "Measurement rules" and "The
decision loop"; paper Sec. 3.6."""
