"""Unit conversions at the user interface (inside, everything is SI).

Pipe records in North America give chainage in feet and diameters in inches; the field check
prints and reports both."""

#: metres per international foot (exact)
M_PER_FT = 0.3048
#: millimetres per inch (exact)
MM_PER_IN = 25.4
#: metres per inch (pipe sizes are nominal inches)
M_PER_IN = 0.0254
