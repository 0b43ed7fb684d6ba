"""Evaluation: reconstruction metrics, the rate-distortion bench with its baseline codecs, and the
place-recognition protocols with the Scan Context baseline."""
