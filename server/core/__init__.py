"""The leaves every layer may use: atomic files and their SHA-256 (``files``), JSON of numpy
and datetime values (``jsonable``), the words more than one layer speaks (``vocabulary``:
a servo job's states). Standard library and numpy only; imports nothing of the
server.
"""
