"""hett-uav: an onboard aerial vision-and-language navigation agent (HETT) on the CityNav benchmark."""

__version__ = "0.1.0"
