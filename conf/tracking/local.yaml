{tracking_uri: 'sqlite:///mlflow.db', experiment: edgedrive}
