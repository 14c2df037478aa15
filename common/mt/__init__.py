"""The Xsens MT binary protocol (MT Low Level Communication Protocol).

``frame``: message framing and the streaming parser; ``tables``: message identifiers, error
codes, baud rate codes; ``mtdata2``: the MTData2 data identifier table, decoder and encoder;
``commands``: request builders and reply decoders; ``samples``: sample assembly with unwrapped
device time and packet counter.
"""
