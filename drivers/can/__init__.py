"""CAN encoders through python-can.

* :mod:`~drivers.can.decode` -- pure decoders (CiA 406, ODrive, DBC): ``EncoderDecoder``,
  ``unwrap_ticks``, ``TickUnwrapper``; the same code for live buses and logs.
* :mod:`~drivers.can.bank` -- ``DecoderBank`` (the robot's arbitration-id table: frame -> readings)
  and ``EncoderOdometer`` (distance from readings); replay, live and the check share them.
* :mod:`~drivers.can.source` -- ``CanSource``: a live python-can bus as CanFrames with health.
* :mod:`~drivers.can.logfiles` -- ``read_can_log`` / ``write_can_log``: candump -L, ASC, BLF.
"""
