"""Physical constants (SI)."""

#: Gas constant (J / (mol K)).
R_GAS = 8.314462618
#: Faraday constant (C / mol).
FARADAY = 96485.33212
#: 0 degC in kelvin.
KELVIN = 273.15

#: Index of the current direction in every direction-dependent array of lpvjax (models, circuits,
#: tables): 0 charge (current < 0), 1 discharge (current > 0, positive by convention).
CHARGE, DISCHARGE = 0, 1

#: Currents below this C-rate count as rest (a cycler's noise at rest), not as load: in
#: :mod:`lpvjax.coverage` (which directions a test excites) and :mod:`lpvjax.localise`.
REST_C_RATE = 0.01
