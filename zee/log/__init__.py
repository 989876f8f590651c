"""zee's logs: recording the bus into MCAP files, and reading, inspecting, exporting and replaying them.

One concept per module, in pipeline order:

* :mod:`~zee.log.layout` what a log holds (topics, metadata, timestamps, garbage, liveliness)
* :mod:`~zee.log.schema` the message types by name and the JSON Schema stored with each channel
* :mod:`~zee.log.mcap` the MCAP writer (chunks, indexes, background compression)
* :mod:`~zee.log.files` naming, finding and pruning log files
* :mod:`~zee.log.writer` received samples into files: routing, validation, garbage, rotation
* :mod:`~zee.log.recorder` the recorder service on Zenoh; :mod:`~zee.log.record` its ``zee record`` command
* :mod:`~zee.log.reader` every message of finished and unfinished files
* :mod:`~zee.log.info`, :mod:`~zee.log.goals`, :mod:`~zee.log.plot`, :mod:`~zee.log.export`, :mod:`~zee.log.replay`,
  :mod:`~zee.log.dummy` (:mod:`~zee.log.dummy_setpoints`) what is done with a log; :mod:`~zee.log.cli` their
  commands

Nothing is imported here, so that a tool pays only for the modules it uses.
"""
