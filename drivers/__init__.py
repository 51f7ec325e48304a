"""Device I/O for the gratings: pure codecs plus transports, producing EncoderSample values.

Drivers know nothing of RSI or control.
"""
