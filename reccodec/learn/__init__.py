"""Learning RecNet: the model (Table I), losses (eqs. 2-5), training loop, augmentation and the
dataset registry. Needs torch; nothing on the codec path imports this package."""
