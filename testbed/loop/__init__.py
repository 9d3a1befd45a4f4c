"""A run of a scenario: the step loop (:mod:`.sim`, :func:`~testbed.loop.sim.simulate`),
the events applied during it (:mod:`.events`), the checks before step 0
(:mod:`.preflight`), expectations on its summary (:mod:`.expectations`), and
:mod:`.wiring`, the one module outside ``testbed/fast/`` that picks the compiled forms."""
