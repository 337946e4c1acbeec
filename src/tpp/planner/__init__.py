"""Planning: stage costs, dynamic programming and the planners built on them."""
