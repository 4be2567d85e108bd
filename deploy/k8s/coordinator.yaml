# The coordinator of one run, with its router and learner, behind a Service that actors
# connect to (`tcp/crl-router:7447`). The run directory lives on a volume, so a restarted
# pod resumes the run (`--continue`). Image: deploy/container/Containerfile.
#   kubectl apply -f deploy/k8s/coordinator.yaml -f deploy/k8s/actors.yaml
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: crl-runs
spec:
  accessModes: ["ReadWriteOnce"]
  resources:
    requests:
      storage: 20Gi
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: crl-coordinator
  labels: {app: crl, role: coordinator}
spec:
  replicas: 1
  strategy: {type: Recreate}
  selector:
    matchLabels: {app: crl, role: coordinator}
  template:
    metadata:
      labels: {app: crl, role: coordinator}
    spec:
      containers:
        - name: coordinator
          image: crl:latest
          command: ["/opt/crl/target/release/coordinator"]
          args: ["start", "configs/quickstart.toml", "--listen", "tcp/0.0.0.0:7447", "--insecure",
                 "--run-dir", "/data/runs/quickstart", "--actors", "0", "--continue"]
          ports:
            - {name: zenoh, containerPort: 7447}
          resources:
            requests: {cpu: "2", memory: 4Gi}
          volumeMounts:
            - {name: runs, mountPath: /data/runs}
      terminationGracePeriodSeconds: 90
      volumes:
        - name: runs
          persistentVolumeClaim: {claimName: crl-runs}
---
apiVersion: v1
kind: Service
metadata:
  name: crl-router
spec:
  selector: {app: crl, role: coordinator}
  ports:
    - {name: zenoh, port: 7447, targetPort: 7447}
