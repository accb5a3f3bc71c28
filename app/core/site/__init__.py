"""The site: its layout file, the commissioning flow's steps and rules, acceptance of the survey, the revisit, the floor plan."""
