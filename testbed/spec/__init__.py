"""What a run is asked to do: scenario and study files, read and validated.

- :mod:`testbed.spec.model`: the frozen :class:`~testbed.spec.model.Scenario` and its parts.
- :mod:`testbed.spec.scenario`: TOML -> a validated Scenario (``load_scenario``,
  ``parse_scenario``, ``--set`` overrides); :class:`~testbed.spec.scenario.ScenarioError`.
- :mod:`testbed.spec.checks`, :mod:`testbed.spec.schema`: the check of one value or table,
  and the file's keys each with its check; :mod:`testbed.spec.validate`: the checks across
  keys, and the Scenario built from the clean values.
- :mod:`testbed.spec.bounds`: the input's sizes, checked before it is parsed.
- :mod:`testbed.spec.plausibility`: warnings for valid values far outside their range.
- :mod:`testbed.spec.bundled`: the bundled scenarios by name.
- :mod:`testbed.spec.study`: study files (a sweep's runs).
- :mod:`testbed.spec.reference`: ``docs/scenario-reference.md`` generated from the schema.
"""
