"""Valun shared library: message schemas, Zenoh key space, bus, geodesy, sea domain,
mission clock and scenario configuration. Every service imports from here; nothing here
talks to hardware except `bus` (Zenoh)."""
