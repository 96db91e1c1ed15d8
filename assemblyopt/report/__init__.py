"""The report wing: looking at plans (meshcat viewer page, step pictures, charts, headless
Chromium).

It reads plan folders and in-memory domain objects: it may import the domain
(``assemblyopt``'s own modules) and nothing above it (no solver, no pipeline).
"""
