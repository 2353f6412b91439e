"""The leaves every layer may use: atomic files and their SHA-256 (``files``), JSON of numpy
and datetime values (``jsonable``). Standard library and numpy only; imports nothing of the
server.
"""
