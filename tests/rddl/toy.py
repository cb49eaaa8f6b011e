"""A two-box toy RDDL problem shared by the RDDL front-end tests."""

DOMAIN = """domain toy_mdp {
  types { box : object; };
  pvariables {
    P(box) : { non-fluent, real, default = 0.3 };
    on(box) : { state-fluent, bool, default = false };
    flip(box) : { action-fluent, bool, default = false };
  };
  cpfs {
    on'(?b) = if (flip(?b)) then KronDelta(~on(?b)) else Bernoulli(P(?b));
  };
  reward = sum_{?b : box} on(?b);
}
"""

INSTANCE = """non-fluents nf_toy {
  domain = toy_mdp;
  objects { box : {b1, b2}; };
  non-fluents { P(b2) = 0.9; };
}
instance toy_1 {
  domain = toy_mdp;
  non-fluents = nf_toy;
  init-state { on(b1); };
  max-nondef-actions = 1;
  horizon = 10;
  discount = 1.0;
}
"""
