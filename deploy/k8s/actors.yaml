# Actors as a Deployment: `kubectl scale deployment crl-actors --replicas=N`. Each pod is
# one actor of one core, named by its pod, serving run after run (--follow); a pod that dies
# hands its leases back when its liveliness token vanishes, and the Deployment replaces it.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: crl-actors
  labels: {app: crl, role: actor}
spec:
  replicas: 4
  selector:
    matchLabels: {app: crl, role: actor}
  template:
    metadata:
      labels: {app: crl, role: actor}
    spec:
      containers:
        - name: actor
          image: crl:latest
          command: ["/opt/crl/target/release/actor"]
          args: ["--connect", "tcp/crl-router:7447", "--insecure", "--id", "$(POD_NAME)", "--processes", "1", "--follow"]
          env:
            - name: POD_NAME
              valueFrom: {fieldRef: {fieldPath: metadata.name}}
            - {name: OMP_NUM_THREADS, value: "1"}
          resources:
            requests: {cpu: "1", memory: 2Gi}
            limits: {cpu: "1"}
      terminationGracePeriodSeconds: 60
