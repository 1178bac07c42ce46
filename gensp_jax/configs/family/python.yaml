# Your own Python family: gensp-train family._target_=my_pkg.my_module:make_family (the builder's
# keyword arguments are this group's keys: +family.n_tasks=4 ...). A registered entry point of
# group gensp_jax.families is named like ours instead: family.name=my_robot.
_target_: ???
