# No logging (metrics still reach the progress bar and the final summary).
backend: none
