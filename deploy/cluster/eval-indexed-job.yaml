# A closed-loop evaluation fanned out as a Kubernetes Indexed Job: pod i evaluates shard i of 8
# (scenario k of the split belongs to shard k mod 8) into a shared volume; the merge Job joins
# the shard reports once every index has succeeded.
#
#   kubectl apply -f deploy/cluster/eval-indexed-job.yaml
#   kubectl wait --for=condition=complete job/asyncdriver-eval --timeout=2h
#   kubectl create job asyncdriver-merge --from=cronjob/asyncdriver-merge
#
# The image holds the release binaries in /usr/local/bin; the claim `asyncdriver-eval` is a
# ReadWriteMany volume. `completions` and the shard count in --shard must agree.
apiVersion: batch/v1
kind: Job
metadata:
  name: asyncdriver-eval
spec:
  completionMode: Indexed
  completions: 8
  parallelism: 8
  backoffLimitPerIndex: 1
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: eval
          image: asyncdriver-rs:latest
          resources:
            requests: { cpu: "2", memory: 4Gi }
          command: ["/bin/sh", "-c"]
          args:
            - >-
              asyncdriver-sim eval --split hard20 --planner log-replay,idm,pdm-closed --jobs 2 --quiet
              --shard "${JOB_COMPLETION_INDEX}/8"
              --out-dir "/results/shard-${JOB_COMPLETION_INDEX}"
          volumeMounts:
            - { name: results, mountPath: /results }
      volumes:
        - name: results
          persistentVolumeClaim: { claimName: asyncdriver-eval }
---
# Suspended: it never runs on a schedule, only when a Job is created from it after the shards.
apiVersion: batch/v1
kind: CronJob
metadata:
  name: asyncdriver-merge
spec:
  schedule: "0 0 1 1 *"
  suspend: true
  jobTemplate:
    spec:
      template:
        spec:
          restartPolicy: Never
          containers:
            - name: merge
              image: asyncdriver-rs:latest
              command: ["/bin/sh", "-c"]
              args:
                - asyncdriver-sim merge /results/report.json /results/shard-*/report.json --csv /results/report.csv
              volumeMounts:
                - { name: results, mountPath: /results }
          volumes:
            - name: results
              persistentVolumeClaim: { claimName: asyncdriver-eval }
