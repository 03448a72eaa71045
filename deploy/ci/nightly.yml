# Nightly certification: the CI gate. Copy to .github/workflows/nightly.yml in the repository
# that CI runs from (deploy/README.md, "Nightly certification").
#
# Certifies jobs/nightly.toml on an embedded cluster, checks the certificate's integrity
# (`bpicert verify CERT`: every file against manifest.json, the values against the spec;
# exit 2 on damage), writes the report, and compares the certificate with
# jobs/baselines/nightly/: `bpicert verify` checks both certificates the same way first,
# then exits 1 on a regression (a region's verdict worse than the baseline's, an LMI margin
# lost, ...) and the run fails. The certificate, the report and verify's list are uploaded
# whatever the outcome.
#
# Refreshing the baseline is deliberate, never automatic: run this workflow by hand with
# refresh_baseline = true; it uploads the candidate as the "nightly-baseline-candidate"
# artifact, which a person reviews and commits to jobs/baselines/nightly/.
#
# The `run:` commands of the steps with an `id` are executed verbatim by tests/test_nightly.py
# on a reduced copy of the nightly job: keep them free of ${{ }} expressions (use env:).
name: nightly-certification

on:
  schedule:
    - cron: "17 2 * * *"
  workflow_dispatch:
    inputs:
      refresh_baseline:
        description: "Also produce a baseline candidate from this run (review, then commit it)"
        type: boolean
        default: false

permissions:
  contents: read

concurrency:
  group: nightly-certification
  cancel-in-progress: false

defaults:
  run:
    # explicit bash: -e and -o pipefail, so `verify | tee` still fails on a regression
    shell: bash

jobs:
  certify:
    runs-on: ubuntu-latest
    timeout-minutes: 180
    env:
      CERTIFICATE: certificates/nightly
      BASELINE: jobs/baselines/nightly
      REFRESH_BASELINE: ${{ inputs.refresh_baseline || false }}
    steps:
      - uses: actions/checkout@v4

      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"

      - name: Install (the README's command)
        id: install
        run: make setup

      - name: Certify jobs/nightly.toml on an embedded cluster
        id: certify
        run: .venv/bin/bpicert run jobs/nightly.toml --out "$CERTIFICATE"

      - name: Check the certificate's integrity (manifest, values)
        id: integrity
        run: .venv/bin/bpicert verify "$CERTIFICATE"

      - name: Report
        id: report
        run: .venv/bin/bpicert report "$CERTIFICATE"

      - name: Verify against the baseline (fails on regression)
        id: verify
        run: |
          .venv/bin/bpicert verify "$CERTIFICATE" --baseline "$BASELINE" | tee verify.txt

      - name: Baseline candidate (manual refresh only)
        id: baseline-candidate
        if: ${{ !cancelled() && steps.report.outcome == 'success' }}
        run: |
          if [ "$REFRESH_BASELINE" = "true" ]; then
            rm -rf baseline-candidate
            cp -r "$CERTIFICATE" baseline-candidate
            # verify reads the tables; the maps stay in the certificate artifact
            rm -f baseline-candidate/*.png
          fi

      - name: Summary
        id: summary
        if: always()
        run: |
          {
            echo "## Nightly certification"
            if [ -f "$CERTIFICATE/summary.md" ]; then cat "$CERTIFICATE/summary.md"; fi
            if [ -f verify.txt ]; then echo '```'; cat verify.txt; echo '```'; fi
          } >> "$GITHUB_STEP_SUMMARY"

      - name: Upload the certificate, the report and verify's list
        if: always()
        uses: actions/upload-artifact@v4
        with:
          name: nightly-certificate
          path: |
            certificates/nightly
            verify.txt
          if-no-files-found: warn
          retention-days: 90

      - name: Upload the baseline candidate
        if: ${{ always() && env.REFRESH_BASELINE == 'true' }}
        uses: actions/upload-artifact@v4
        with:
          name: nightly-baseline-candidate
          path: baseline-candidate
          if-no-files-found: error
