"""The engine's solvers: one Levenberg-Marquardt loop over a small problem protocol
(engine.solve.lm) and the priors of the lifted energy as energies, residuals and Jacobians
(engine.solve.priors). Personalisation (engine.fit.personalize), training
(engine.learn.trainer) and the finger IK (engine.fit.ik) are problems of this loop."""
