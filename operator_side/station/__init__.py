"""The operator station: a person drives the emulated car from a web page (issue 15).

``srpt station`` / ``srpt run --operator human``: :mod:`.node` (the operator node with a
person deciding), :mod:`.pilot` (pure: input, dead-man, what is sent), :mod:`.server`
(aiohttp in its own thread), :mod:`.config` (address, token, mapping), ``static/`` (the
page: plain HTML, JavaScript and a 2D canvas).
"""
