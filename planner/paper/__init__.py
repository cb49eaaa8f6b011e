"""The paper's experiments as library code: synthetic MDPs and exact inference types (Figure 2), the concave
VI bound (VI CVX), the reactivity-avoidance MDP."""
