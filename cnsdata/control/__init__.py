"""What acts in a closed loop: the policy interface and PBVS oracle, the classical baselines,
the servo stepper. Imports base and geometry only (see :mod:`cnsdata`)."""
