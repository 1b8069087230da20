"""The one exception the add-on raises for bad input: its message names the file and the problem."""


class OnboardingError(Exception):
    """Onboarding failed because of its input (a model, a texture, an output folder) or was stopped."""
