"""Physical constants (SI)."""

#: Gas constant (J / (mol K)).
R_GAS = 8.314462618
#: Faraday constant (C / mol).
FARADAY = 96485.33212
#: 0 degC in kelvin.
KELVIN = 273.15
